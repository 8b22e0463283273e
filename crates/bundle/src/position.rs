//! `position.csv`: parsing, the validation rules and the stored warnings.

use std::io::Read;
use std::ops::Range;

use serde::Serialize;

use crate::issue::{Issue, Location, Reason, Warning, WarningKind};

/// File name of the position log.
pub const POSITION_FILE: &str = "position.csv";

/// km/h → m/s.
pub const KMH: f64 = 1.0 / 3.6;

/// Coverage tolerance of the spec: first fix at most 1 s after the first
/// sample, last fix at most 1 s before the recording ends.
pub const COVERAGE_TOLERANCE_S: f64 = 1.0;
/// Below this speed no detection is attempted (spec), m/s.
pub const SLOW_SPEED_M_S: f64 = 10.0 * KMH;
/// Relative speed mismatch above which the odometer is suspect (spec: 20%).
pub const ODOMETER_TOLERANCE: f64 = 0.2;
/// Duration the mismatch must exceed to warn (spec: 10 s).
pub const ODOMETER_MIN_DURATION_S: f64 = 10.0;
/// Window over which implied and reported speeds are compared. Fix jitter of
/// ~0.3 m would make 0.1 s differences meaningless (3 m/s noise); over 2 s at
/// 80 km/h it is below 1% of the 44 m travelled.
pub const ODOMETER_WINDOW_S: f64 = 2.0;
/// A chainage break: between consecutive fixes of one line the km difference
/// departs from the distance integrated from `speed_kmh` by more than
/// `CHAINAGE_BREAK_M + 0.5 × that distance` (m). Odometer scale errors
/// (tens of per cent) stay well under it; a chainage jump does not.
pub const CHAINAGE_BREAK_M: f64 = 10.0;

/// One position fix, SI units.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fix {
    /// Seconds since the first WAV sample.
    pub t_s: f64,
    /// Line number (Streckennummer) as text.
    pub line: String,
    /// Line chainage of the reference point, m (`km × 1000`).
    pub chainage_m: f64,
    /// Speed over ground, m/s (`speed_kmh / 3.6`), non-negative.
    pub speed_m_s: f64,
    /// Track number, if given.
    pub track: Option<String>,
    /// WGS84 latitude, degrees, if given.
    pub lat_deg: Option<f64>,
    /// WGS84 longitude, degrees, if given.
    pub lon_deg: Option<f64>,
}

const REQUIRED: [&str; 4] = ["t_s", "line", "km", "speed_kmh"];
const OPTIONAL: [&str; 3] = ["track", "lat", "lon"];

/// Cap on findings per CSV file, so a garbage file yields a readable report.
pub(crate) const MAX_ISSUES_PER_FILE: usize = 1000;
/// Unknown CSV columns warned about by name; the rest are counted.
const MAX_IGNORED_COLUMNS: usize = 20;

/// Column indices resolved from a header, or the header's issues.
pub(crate) fn resolve_header(
    file: &str,
    header: &csv::StringRecord,
    required: &[&str],
    optional: &[&str],
    warnings: &mut Vec<Warning>,
) -> Result<Vec<Option<usize>>, Vec<Issue>> {
    let mut issues = Vec::new();
    let names: Vec<&str> = header.iter().collect();
    // A header line may hold millions of columns: the findings are capped, unknown
    // columns named up to a limit and then counted, duplicates found by hashing.
    let mut seen = std::collections::HashSet::new();
    let mut unknown = 0usize;
    let at_column = |n: &str, r: Reason| {
        Issue::new(
            file,
            Location::Column {
                column: crate::text::excerpt(n),
            },
            r,
        )
    };
    for n in &names {
        if let Some(r) = crate::text::control_reason(n, false) {
            push_capped(&mut issues, at_column(n, r));
        } else if !seen.insert(*n) {
            let r = Reason::Duplicate {
                what: "column".to_owned(),
                name: crate::text::excerpt(n),
            };
            push_capped(&mut issues, at_column(n, r));
        } else if !required.contains(n) && !optional.contains(n) {
            unknown += 1;
            if unknown <= MAX_IGNORED_COLUMNS {
                let n = crate::text::excerpt(n);
                warnings.push(Warning {
                    file: file.to_owned(),
                    at: Location::Column { column: n.clone() },
                    kind: WarningKind::IgnoredField { name: n.clone() },
                    message: format!("{file} column `{n}`: not part of smw-trip/1, ignored"),
                });
            }
        }
    }
    if unknown > MAX_IGNORED_COLUMNS {
        let more = unknown - MAX_IGNORED_COLUMNS;
        warnings.push(Warning {
            file: file.to_owned(),
            at: Location::File,
            kind: WarningKind::IgnoredField {
                name: format!("and {more} more"),
            },
            message: format!("{file}: and {more} more columns not part of smw-trip/1, ignored"),
        });
    }
    let mut cols = Vec::new();
    for r in required {
        let idx = names.iter().position(|n| n == r);
        if idx.is_none() {
            push_capped(
                &mut issues,
                Issue::new(
                    file,
                    Location::Column {
                        column: (*r).to_owned(),
                    },
                    Reason::Missing,
                ),
            );
        }
        cols.push(idx);
    }
    if issues.len() >= MAX_ISSUES_PER_FILE {
        issues.push(Issue::new(
            file,
            Location::File,
            Reason::MalformedRow {
                detail: format!("more than {MAX_ISSUES_PER_FILE} errors; later ones not listed"),
            },
        ));
    }
    for o in optional {
        cols.push(names.iter().position(|n| n == o));
    }
    if issues.is_empty() {
        Ok(cols)
    } else {
        Err(issues)
    }
}

/// CSV reader with the bundle's conventions: header row, trimmed fields,
/// variable field counts reported by us (with the row) rather than by csv.
pub(crate) fn csv_reader<R: Read>(r: R) -> csv::Reader<R> {
    csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(r)
}

/// A record of a CSV file with its line number, or `None` (and the issue recorded)
/// when it is malformed, has another number of fields than the header, or a field
/// holds a control character (a field of one line: names, ids and numbers are text
/// without them).
pub(crate) fn well_formed_record(
    f: &str,
    header: &csv::StringRecord,
    rec: Result<csv::StringRecord, csv::Error>,
    issues: &mut Vec<Issue>,
) -> Option<(u64, csv::StringRecord)> {
    let (line, detail) = match rec {
        Err(e) => (e.position().map_or(0, csv::Position::line), e.to_string()),
        Ok(r) if r.len() != header.len() => (
            r.position().map_or(0, csv::Position::line),
            format!("{} fields, the header has {}", r.len(), header.len()),
        ),
        Ok(r) => {
            let line = r.position().map_or(0, csv::Position::line);
            let control = r.iter().zip(header.iter()).find_map(|(v, col)| {
                crate::text::control_reason(v, false).map(|reason| (col, reason))
            });
            let Some((col, reason)) = control else {
                return Some((line, r));
            };
            push_capped(issues, row_issue(f, line, Some(col), reason));
            return None;
        }
    };
    push_capped(
        issues,
        row_issue(f, line, None, Reason::MalformedRow { detail }),
    );
    None
}

/// Push a row issue unless the cap is reached.
pub(crate) fn push_capped(issues: &mut Vec<Issue>, issue: Issue) {
    if issues.len() < MAX_ISSUES_PER_FILE {
        issues.push(issue);
    }
}

pub(crate) fn row_issue(file: &str, line: u64, column: Option<&str>, reason: Reason) -> Issue {
    Issue::new(
        file,
        Location::Row {
            line,
            column: column.map(str::to_owned),
        },
        reason,
    )
}

pub(crate) fn invalid(found: &str, expected: &str) -> Reason {
    Reason::Invalid {
        found: crate::text::excerpt(found),
        expected: expected.to_owned(),
    }
}

/// Parse a finite f64 from a required field.
pub(crate) fn parse_number(v: &str) -> Result<f64, Reason> {
    if v.is_empty() {
        return Err(Reason::Missing);
    }
    match v.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        _ => Err(invalid(v, "a finite decimal number")),
    }
}

/// Parse a `km` field: finite, and finite in metres too (`1.7976931348623157e308` km
/// is a finite f64 but an infinite chainage).
pub(crate) fn parse_km(v: &str) -> Result<f64, Reason> {
    match parse_number(v)? {
        x if (x * 1000.0).is_finite() => Ok(x),
        _ => Err(invalid(v, "a finite decimal number of km")),
    }
}

/// Parse and validate `position.csv` (all rules except coverage, which needs
/// the recording's duration: [`check_coverage`]).
pub fn parse_positions(
    reader: impl Read,
    warnings: &mut Vec<Warning>,
) -> Result<Vec<Fix>, Vec<Issue>> {
    let f = POSITION_FILE;
    let mut rdr = csv_reader(reader);
    let header = match rdr.headers() {
        Ok(h) => h.clone(),
        Err(e) => {
            return Err(vec![Issue::new(
                f,
                Location::Row {
                    line: 1,
                    column: None,
                },
                Reason::MalformedRow {
                    detail: e.to_string(),
                },
            )]);
        }
    };
    if header.len() == 1 && header.get(0) == Some("") {
        return Err(vec![Issue::new(f, Location::File, Reason::Empty)]);
    }
    let cols = resolve_header(f, &header, &REQUIRED, &OPTIONAL, warnings)?;
    let mut issues = Vec::new();
    let mut fixes: Vec<Fix> = Vec::new();
    let mut last_t: Option<f64> = None;
    for rec in rdr.records() {
        let Some((line_no, rec)) = well_formed_record(f, &header, rec, &mut issues) else {
            continue;
        };
        let field = |i: usize| cols[i].and_then(|c| rec.get(c)).unwrap_or("");
        let mut row_ok = true;
        let mut num = |i: usize, issues: &mut Vec<Issue>| {
            let parsed = if REQUIRED[i] == "km" {
                parse_km(field(i))
            } else {
                parse_number(field(i))
            };
            match parsed {
                Ok(x) => Some(x),
                Err(r) => {
                    row_ok = false;
                    push_capped(issues, row_issue(f, line_no, Some(REQUIRED[i]), r));
                    None
                }
            }
        };
        let t = num(0, &mut issues);
        let km = num(2, &mut issues);
        let speed = num(3, &mut issues);
        let line = field(1);
        if line.is_empty() {
            row_ok = false;
            push_capped(
                &mut issues,
                row_issue(f, line_no, Some("line"), Reason::Missing),
            );
        }
        if let Some(v) = speed {
            if v < 0.0 {
                row_ok = false;
                push_capped(
                    &mut issues,
                    row_issue(
                        f,
                        line_no,
                        Some("speed_kmh"),
                        Reason::NegativeSpeed { speed_kmh: v },
                    ),
                );
            }
        }
        let mut angle = |i: usize, limit: f64, issues: &mut Vec<Issue>| -> Option<f64> {
            let v = field(i);
            if v.is_empty() {
                return None;
            }
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x.abs() <= limit => Some(x),
                _ => {
                    row_ok = false;
                    push_capped(
                        issues,
                        row_issue(
                            f,
                            line_no,
                            Some(OPTIONAL[i - 4]),
                            invalid(v, &format!("degrees within ±{limit}")),
                        ),
                    );
                    None
                }
            }
        };
        let lat = angle(5, 90.0, &mut issues);
        let lon = angle(6, 180.0, &mut issues);
        if let Some(t) = t {
            if let Some(prev) = last_t {
                if t <= prev {
                    row_ok = false;
                    push_capped(
                        &mut issues,
                        row_issue(
                            f,
                            line_no,
                            Some("t_s"),
                            Reason::NotIncreasing {
                                previous: prev,
                                this: t,
                            },
                        ),
                    );
                }
            }
            // Compare the next row with the latest time seen, valid or not,
            // so one bad row does not cascade into many.
            last_t = Some(last_t.map_or(t, |p| p.max(t)));
        }
        if let (true, Some(t_s), Some(km), Some(speed)) = (row_ok, t, km, speed) {
            let track = field(4);
            fixes.push(Fix {
                t_s,
                line: line.to_owned(),
                chainage_m: km * 1000.0,
                speed_m_s: speed * KMH,
                track: (!track.is_empty()).then(|| track.to_owned()),
                lat_deg: lat,
                lon_deg: lon,
            });
        }
    }
    if issues.len() >= MAX_ISSUES_PER_FILE {
        issues.push(Issue::new(
            f,
            Location::File,
            Reason::MalformedRow {
                detail: format!("more than {MAX_ISSUES_PER_FILE} errors; later ones not listed"),
            },
        ));
    }
    if issues.is_empty() && fixes.is_empty() {
        issues.push(Issue::new(f, Location::File, Reason::Empty));
    }
    if issues.is_empty() {
        odometer_warnings(&fixes, warnings);
        slow_warnings(&fixes, warnings);
        Ok(fixes)
    } else {
        Err(issues)
    }
}

/// The coverage rule: first fix at most 1 s after the first sample, last fix
/// at most 1 s before the end of the recording (`duration_s` = frames / fs).
pub fn check_coverage(fixes: &[Fix], duration_s: f64) -> Vec<Issue> {
    let mut out = Vec::new();
    let (Some(first), Some(last)) = (fixes.first(), fixes.last()) else {
        return out;
    };
    if first.t_s > COVERAGE_TOLERANCE_S {
        out.push(Issue::new(POSITION_FILE, Location::Field { path: "t_s".to_owned() }, Reason::NotCovering {
            detail: format!("first fix at {:.3} s, more than {COVERAGE_TOLERANCE_S} s after the first sample", first.t_s),
        }));
    }
    if last.t_s < duration_s - COVERAGE_TOLERANCE_S {
        out.push(Issue::new(POSITION_FILE, Location::Field { path: "t_s".to_owned() }, Reason::NotCovering {
            detail: format!(
                "last fix at {:.3} s, more than {COVERAGE_TOLERANCE_S} s before the recording ends at {duration_s:.3} s",
                last.t_s
            ),
        }));
    }
    out
}

/// Whether the interval between fixes `a` and `b` is a line change or a
/// chainage break (see [`CHAINAGE_BREAK_M`]).
pub fn is_discontinuity(a: &Fix, b: &Fix) -> bool {
    if a.line != b.line {
        return true;
    }
    let travelled = 0.5 * (a.speed_m_s + b.speed_m_s) * (b.t_s - a.t_s);
    ((b.chainage_m - a.chainage_m).abs() - travelled).abs() > CHAINAGE_BREAK_M + 0.5 * travelled
}

/// Index ranges of fixes without line changes or chainage breaks inside.
pub fn continuous_runs(fixes: &[Fix]) -> Vec<Range<usize>> {
    let mut runs = Vec::new();
    let mut start = 0;
    for i in 1..fixes.len() {
        if is_discontinuity(&fixes[i - 1], &fixes[i]) {
            runs.push(start..i);
            start = i;
        }
    }
    if !fixes.is_empty() {
        runs.push(start..fixes.len());
    }
    runs
}

fn time_warning(kind: WarningKind, start_s: f64, end_s: f64, what: &str) -> Warning {
    Warning {
        file: POSITION_FILE.to_owned(),
        at: Location::Time { start_s, end_s },
        kind,
        message: format!("{POSITION_FILE} t {start_s:.1}..{end_s:.1} s: {what}"),
    }
}

/// Suspect odometer: within each continuous run, windows of
/// [`ODOMETER_WINDOW_S`] starting at each fix compare the km distance
/// `|s_j − s_i|` with `∫ v dt` (trapezoid over the fixes); a window is
/// suspect when the two differ by more than 20% of the latter and the mean
/// speed is at least 10 km/h. A union of consecutive suspect windows longer
/// than 10 s is one warning.
pub fn odometer_warnings(fixes: &[Fix], warnings: &mut Vec<Warning>) {
    for run in continuous_runs(fixes) {
        let f = &fixes[run];
        // dist[k]: integrated distance from f[0] to f[k].
        let mut dist = vec![0.0; f.len()];
        for k in 1..f.len() {
            dist[k] = dist[k - 1]
                + 0.5 * (f[k - 1].speed_m_s + f[k].speed_m_s) * (f[k].t_s - f[k - 1].t_s);
        }
        let mut stretch: Option<(f64, f64, f64)> = None; // start, end, max rel
        let mut j = 0;
        let mut flush = |s: &mut Option<(f64, f64, f64)>| {
            if let Some((a, b, rel)) = s.take() {
                if b - a > ODOMETER_MIN_DURATION_S {
                    warnings.push(time_warning(
                        WarningKind::SuspectOdometer { max_relative_difference: rel },
                        a,
                        b,
                        &format!("speed implied by km differs from speed_kmh by up to {:.0}%: suspect odometer", rel * 100.0),
                    ));
                }
            }
        };
        for i in 0..f.len() {
            j = j.max(i + 1);
            while j < f.len() && f[j].t_s - f[i].t_s < ODOMETER_WINDOW_S {
                j += 1;
            }
            if j >= f.len() {
                break;
            }
            let dt = f[j].t_s - f[i].t_s;
            let by_speed = dist[j] - dist[i];
            let by_km = (f[j].chainage_m - f[i].chainage_m).abs();
            let suspect = by_speed / dt >= SLOW_SPEED_M_S
                && (by_km - by_speed).abs() > ODOMETER_TOLERANCE * by_speed;
            if suspect {
                let rel = (by_km - by_speed).abs() / by_speed;
                stretch = Some(match stretch {
                    Some((a, _, r)) => (a, f[j].t_s, r.max(rel)),
                    None => (f[i].t_s, f[j].t_s, rel),
                });
            } else {
                flush(&mut stretch);
            }
        }
        flush(&mut stretch);
    }
}

/// Maximal runs of fixes slower than 10 km/h, one warning each.
pub fn slow_warnings(fixes: &[Fix], warnings: &mut Vec<Warning>) {
    let mut start: Option<usize> = None;
    for (i, fx) in fixes.iter().enumerate() {
        let slow = fx.speed_m_s < SLOW_SPEED_M_S;
        match (slow, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                warnings.push(slow_warning(&fixes[s], &fixes[i - 1]));
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(s), Some(last)) = (start, fixes.last()) {
        warnings.push(slow_warning(&fixes[s], last));
    }
}

fn slow_warning(a: &Fix, b: &Fix) -> Warning {
    time_warning(
        WarningKind::SlowStretch,
        a.t_s,
        b.t_s,
        "slower than 10 km/h: no detection attempted",
    )
}
