//! `defects.csv`: ground truth of labelled campaigns.

use std::io::Read;

use serde::{Deserialize, Serialize};

use crate::issue::{Issue, Location, Reason, Warning};
use crate::position::{
    MAX_ISSUES_PER_FILE, csv_reader, invalid, parse_km, push_capped, resolve_header, row_issue,
    well_formed_record,
};

/// File name of the ground truth.
pub const DEFECTS_FILE: &str = "defects.csv";

/// A rail of the line, seen in the direction of increasing km.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rail {
    /// Left rail looking towards increasing km.
    Left,
    /// Right rail looking towards increasing km.
    Right,
}

/// Defect kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DefectKind {
    /// Rolling-contact-fatigue squat.
    Squat,
    /// Rail weld.
    Weld,
    /// Insulated rail joint.
    InsulatedJoint,
    /// Anything else.
    Other,
}

impl DefectKind {
    /// Every kind, in `defects.csv`'s order.
    pub const ALL: [Self; 4] = [Self::Squat, Self::Weld, Self::InsulatedJoint, Self::Other];

    /// The name used in `defects.csv` and the API.
    pub fn name(self) -> &'static str {
        match self {
            Self::Squat => "squat",
            Self::Weld => "weld",
            Self::InsulatedJoint => "insulated_joint",
            Self::Other => "other",
        }
    }
}

/// Squat severity class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Light.
    Light,
    /// Moderate.
    Moderate,
    /// Severe.
    Severe,
}

impl Severity {
    /// The severity class of a squat (`shared/spec/detection.md`, "Severity"): light
    /// below 0.3 mm deep; severe deeper than 0.7 mm, or longer than 50 mm and deeper
    /// than 0.4 mm; moderate otherwise.
    pub fn of_squat(depth_m: f64, length_m: f64) -> Self {
        if depth_m > 0.7e-3 || (length_m > 50e-3 && depth_m > 0.4e-3) {
            Self::Severe
        } else if depth_m < 0.3e-3 {
            Self::Light
        } else {
            Self::Moderate
        }
    }

    /// The name used in files and the API.
    pub fn name(self) -> &'static str {
        match self {
            Self::Light => "light",
            Self::Moderate => "moderate",
            Self::Severe => "severe",
        }
    }
}

/// One known defect, SI units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Defect {
    /// Unique id within the file.
    pub id: String,
    /// Line number as text.
    pub line: String,
    /// Chainage of the defect's centre, m (`km × 1000`).
    pub chainage_m: f64,
    /// Rail.
    pub rail: Rail,
    /// Kind.
    pub kind: DefectKind,
    /// Severity: present exactly for squats.
    pub severity: Option<Severity>,
    /// Depth, m (`depth_mm / 1000`), if known.
    pub depth_m: Option<f64>,
    /// Length along the rail, m, if known.
    pub length_m: Option<f64>,
    /// Width across the rail head, m, if known.
    pub width_m: Option<f64>,
}

const REQUIRED: [&str; 5] = ["id", "line", "km", "rail", "kind"];
const OPTIONAL: [&str; 4] = ["severity", "depth_mm", "length_mm", "width_mm"];

fn choice<T: Copy>(v: &str, options: &[(&str, T)]) -> Result<T, Reason> {
    if v.is_empty() {
        return Err(Reason::Missing);
    }
    options
        .iter()
        .find(|(n, _)| *n == v)
        .map(|(_, t)| *t)
        .ok_or_else(|| {
            let names: Vec<&str> = options.iter().map(|(n, _)| *n).collect();
            invalid(v, &format!("one of {}", names.join(", ")))
        })
}

/// Parse and validate `defects.csv`: columns `id,line,km,rail,kind` are
/// required; `severity` and the geometry columns may be absent or empty.
/// `severity` is required for squats and must be empty otherwise; geometry
/// values, when given, are finite and positive millimetres.
pub fn parse_defects(
    reader: impl Read,
    warnings: &mut Vec<Warning>,
) -> Result<Vec<Defect>, Vec<Issue>> {
    let f = DEFECTS_FILE;
    let mut rdr = csv_reader(reader);
    let header = match rdr.headers() {
        Ok(h) => h.clone(),
        Err(e) => {
            return Err(vec![row_issue(
                f,
                1,
                None,
                Reason::MalformedRow {
                    detail: e.to_string(),
                },
            )]);
        }
    };
    let cols = resolve_header(f, &header, &REQUIRED, &OPTIONAL, warnings)?;
    let mut issues = Vec::new();
    let mut out: Vec<Defect> = Vec::new();
    // Each id's first line: a hash map, so the check stays linear in the rows.
    let mut ids: std::collections::HashMap<String, u64> = std::collections::HashMap::new();
    for rec in rdr.records() {
        let Some((ln, rec)) = well_formed_record(f, &header, rec, &mut issues) else {
            continue;
        };
        let field = |i: usize| cols[i].and_then(|c| rec.get(c)).unwrap_or("");
        let name = |i: usize| if i < 5 { REQUIRED[i] } else { OPTIONAL[i - 5] };
        let mut ok = true;
        let mut check = |i: usize, r: Result<(), Reason>, issues: &mut Vec<Issue>| {
            if let Err(r) = r {
                ok = false;
                push_capped(issues, row_issue(f, ln, Some(name(i)), r));
            }
        };
        let id = field(0).to_owned();
        check(
            0,
            if id.is_empty() {
                Err(Reason::Missing)
            } else {
                Ok(())
            },
            &mut issues,
        );
        if let Some(first) = ids.get(&id) {
            let r = Reason::Duplicate {
                what: format!("defect id (first on line {first})"),
                name: crate::text::excerpt(&id),
            };
            check(0, Err(r), &mut issues);
        } else if !id.is_empty() {
            ids.insert(id.clone(), ln);
        }
        let line = field(1).to_owned();
        check(
            1,
            if line.is_empty() {
                Err(Reason::Missing)
            } else {
                Ok(())
            },
            &mut issues,
        );
        let km = parse_km(field(2));
        let rail = choice(field(3), &[("left", Rail::Left), ("right", Rail::Right)]);
        let kind = choice(field(4), &DefectKind::ALL.map(|k| (k.name(), k)));
        let sev_text = field(5);
        let severity = if sev_text.is_empty() {
            Ok(None)
        } else {
            choice(
                sev_text,
                &[
                    ("light", Severity::Light),
                    ("moderate", Severity::Moderate),
                    ("severe", Severity::Severe),
                ],
            )
            .map(Some)
        };
        let severity = match (&kind, severity) {
            (Ok(DefectKind::Squat), Ok(None)) => Err(Reason::Missing),
            (Ok(k), Ok(Some(_))) if *k != DefectKind::Squat => {
                Err(invalid(sev_text, "empty (severity applies to squats only)"))
            }
            (_, s) => s,
        };
        let geom = |i: usize| -> Result<Option<f64>, Reason> {
            let v = field(i);
            if v.is_empty() {
                return Ok(None);
            }
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(Some(x / 1000.0)),
                _ => Err(invalid(v, "a positive number of millimetres or empty")),
            }
        };
        let (depth, length, width) = (geom(6), geom(7), geom(8));
        check(2, km.clone().map(|_| ()), &mut issues);
        check(3, rail.clone().map(|_| ()), &mut issues);
        check(4, kind.clone().map(|_| ()), &mut issues);
        check(5, severity.clone().map(|_| ()), &mut issues);
        check(6, depth.clone().map(|_| ()), &mut issues);
        check(7, length.clone().map(|_| ()), &mut issues);
        check(8, width.clone().map(|_| ()), &mut issues);
        if let (
            true,
            Ok(km),
            Ok(rail),
            Ok(kind),
            Ok(severity),
            Ok(depth_m),
            Ok(length_m),
            Ok(width_m),
        ) = (ok, km, rail, kind, severity, depth, length, width)
        {
            out.push(Defect {
                id,
                line,
                chainage_m: km * 1000.0,
                rail,
                kind,
                severity,
                depth_m,
                length_m,
                width_m,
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
    if issues.is_empty() {
        Ok(out)
    } else {
        Err(issues)
    }
}
