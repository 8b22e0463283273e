//! Fuzzing of `position.csv` and `defects.csv` (see `fuzz.rs` for the properties).

use super::*;

/// A CSV's rejection: located findings, at most the cap (1000) and its note.
fn check_csv_rejection(issues: &[Issue], files: &Contents) -> Result<(), TestCaseError> {
    check_rejection(issues, files)?;
    prop_assert!(
        issues.len() <= 1001,
        "{} findings: the cap is 1000",
        issues.len()
    );
    Ok(())
}

pub(super) fn positions_checked(b: &[u8]) -> Result<Option<Vec<bundle::Fix>>, TestCaseError> {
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
            check_csv_rejection(&issues, &files)?;
            Ok(None)
        }
    }
}

pub(super) fn defects_checked(b: &[u8]) -> Result<Option<Vec<bundle::Defect>>, TestCaseError> {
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
            check_csv_rejection(&issues, &files)?;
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
