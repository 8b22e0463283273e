//! Parameter grids (`docs/simulations.md`): a base scenario and axes, each a JSON path of
//! a numeric scenario field with its values (a list, or a range in steps), expanded into
//! the cartesian product of cases; or an explicit list of scenarios. Every case is
//! checked like any scenario before anything runs. And the study table of the cases'
//! summaries, with the series of its summary plots.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};

use crate::error::{FieldError, ScenarioError};
use crate::scenario::{RunLimits, Scenario, ValidScenario};

/// A study's cases as submitted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// The scenario every case starts from (`{}`: the seed paper's reference case).
    #[serde(default)]
    pub base: Value,
    /// The axes of a grid: every combination of their values is a case.
    #[serde(default)]
    pub axes: Vec<Axis>,
    /// Or the cases themselves, each a whole scenario.
    #[serde(default)]
    pub cases: Vec<Value>,
}

/// One axis: the field at `path` (`speed_kmh`, `track.pad_stiffness_mn_per_m`,
/// `surface.squats[0].depth_mm`) takes `values`, or `steps` values evenly spaced from
/// `from` to `to` inclusive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    pub path: String,
    #[serde(default)]
    pub values: Vec<f64>,
    pub from: Option<f64>,
    pub to: Option<f64>,
    pub steps: Option<usize>,
}

/// One case of a grid.
#[derive(Debug, Clone)]
pub struct GridCase {
    /// Its value on each axis, in the axes' order (empty for explicit cases).
    pub coordinates: Vec<f64>,
    /// Its whole scenario.
    pub scenario: Value,
    pub valid: ValidScenario,
}

fn err(path: impl Into<String>, message: impl Into<String>) -> FieldError {
    FieldError {
        path: path.into(),
        message: message.into(),
    }
}

/// One step of a path: a field name, then array indices.
fn steps_of(path: &str) -> Option<Vec<(String, Vec<usize>)>> {
    let mut out = Vec::new();
    for seg in path.split('.') {
        let (name, rest) = seg.split_once('[').map_or((seg, ""), |(n, r)| (n, r));
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return None;
        }
        let mut idx = Vec::new();
        if !rest.is_empty() {
            for part in format!("[{rest}").split('[').skip(1) {
                idx.push(part.strip_suffix(']')?.parse().ok()?);
            }
        }
        out.push((name.to_owned(), idx));
    }
    Some(out)
}

/// The value at `path` in `v`, to read or replace.
fn at_mut<'a>(v: &'a mut Value, path: &str) -> Option<&'a mut Value> {
    let mut cur = v;
    for (name, idx) in steps_of(path)? {
        cur = cur.as_object_mut()?.get_mut(&name)?;
        for i in idx {
            cur = cur.as_array_mut()?.get_mut(i)?;
        }
    }
    Some(cur)
}

/// The values of an axis, or why it has none.
fn axis_values(a: &Axis, at: &str) -> Result<Vec<f64>, FieldError> {
    let range = (a.from, a.to, a.steps);
    let values = match (a.values.is_empty(), range) {
        (false, (None, None, None)) => a.values.clone(),
        (true, (Some(from), Some(to), Some(steps))) => {
            if steps < 2 {
                return Err(err(format!("{at}.steps"), "at least 2"));
            }
            #[allow(clippy::cast_precision_loss)]
            let span = (to - from) / (steps - 1) as f64;
            #[allow(clippy::cast_precision_loss)]
            (0..steps).map(|k| from + span * k as f64).collect()
        }
        (false, _) => {
            return Err(err(
                at,
                "give `values` or `from`, `to` and `steps`, not both",
            ));
        }
        (true, _) => {
            return Err(err(at, "give `values`, or `from`, `to` and `steps`"));
        }
    };
    if let Some(k) = values.iter().position(|v| !v.is_finite()) {
        return Err(err(format!("{at}.values[{k}]"), "not a finite number"));
    }
    Ok(values)
}

/// Every case of `spec`, each checked against `limits`; at most `max_cases`. Every
/// finding, located (`base.…`, `axes[i].…`, `cases[i].…`, `case[i] (…).…`).
pub fn expand(
    spec: &GridSpec,
    limits: &RunLimits,
    max_cases: usize,
) -> Result<Vec<GridCase>, Vec<FieldError>> {
    let mut errors = Vec::new();
    match (spec.axes.is_empty(), spec.cases.is_empty()) {
        (true, true) => return Err(vec![err("axes", "give axes, or the cases themselves")]),
        (false, false) => return Err(vec![err("cases", "give axes or cases, not both")]),
        _ => {}
    }
    if !spec.cases.is_empty() {
        if spec.cases.len() > max_cases {
            return Err(vec![err(
                "cases",
                format!(
                    "{} cases, more than the most a study may have ({max_cases})",
                    spec.cases.len()
                ),
            )]);
        }
        let mut out = Vec::new();
        for (i, c) in spec.cases.iter().enumerate() {
            match check(c, limits, &format!("cases[{i}]")) {
                Ok(valid) => out.push(GridCase {
                    coordinates: Vec::new(),
                    scenario: c.clone(),
                    valid,
                }),
                Err(mut e) => errors.append(&mut e),
            }
        }
        return if errors.is_empty() {
            Ok(out)
        } else {
            Err(errors)
        };
    }
    // The base with every field filled in, so that an axis may name a defaulted one.
    let base = if spec.base.is_null() {
        json!({})
    } else {
        spec.base.clone()
    };
    let full = match serde_json::from_value::<Scenario>(base.clone()) {
        Ok(s) => serde_json::to_value(&s).unwrap_or(Value::Null),
        Err(_) => {
            return Err(check(&base, limits, "base").err().unwrap_or_default());
        }
    };
    let mut axes = Vec::new();
    for (i, a) in spec.axes.iter().enumerate() {
        let at = format!("axes[{i}]");
        if spec.axes[..i].iter().any(|b| b.path == a.path) {
            errors.push(err(
                format!("{at}.path"),
                format!("{:?} is already an axis", a.path),
            ));
            continue;
        }
        let mut probe = full.clone();
        match at_mut(&mut probe, &a.path) {
            Some(Value::Number(_)) => {}
            Some(_) => {
                errors.push(err(
                    format!("{at}.path"),
                    format!("{:?} is not a numeric field", a.path),
                ));
                continue;
            }
            None => {
                errors.push(err(
                    format!("{at}.path"),
                    format!("no scenario field {:?}", a.path),
                ));
                continue;
            }
        }
        match axis_values(a, &at) {
            Ok(v) => axes.push((a.path.clone(), v)),
            Err(e) => errors.push(e),
        }
    }
    if !errors.is_empty() {
        return Err(errors);
    }
    let n = axes
        .iter()
        .try_fold(1usize, |n, (_, v)| n.checked_mul(v.len()))
        .unwrap_or(usize::MAX);
    if n > max_cases {
        return Err(vec![err(
            "axes",
            format!("{n} cases, more than the most a study may have ({max_cases})"),
        )]);
    }
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        // Row-major: the last axis varies fastest.
        let mut rest = k;
        let mut coordinates = vec![0.0; axes.len()];
        for (j, (_, v)) in axes.iter().enumerate().rev() {
            coordinates[j] = v[rest % v.len()];
            rest /= v.len();
        }
        let mut scenario = full.clone();
        for ((path, _), x) in axes.iter().zip(&coordinates) {
            if let Some(slot) = at_mut(&mut scenario, path) {
                *slot = json!(x);
            }
        }
        let label = axes
            .iter()
            .zip(&coordinates)
            .map(|((p, _), x)| format!("{p} = {x}"))
            .collect::<Vec<_>>()
            .join(", ");
        match check(&scenario, limits, &format!("case[{k}] ({label})")) {
            Ok(valid) => out.push(GridCase {
                coordinates,
                scenario,
                valid,
            }),
            Err(mut e) => errors.append(&mut e),
        }
    }
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(errors)
    }
}

/// A scenario's findings, each path prefixed with `at`.
fn check(v: &Value, limits: &RunLimits, at: &str) -> Result<ValidScenario, Vec<FieldError>> {
    let parsed: Result<Scenario, _> = serde_path_to_error::deserialize(v);
    let scenario = parsed.map_err(|e| {
        let p = e.path().to_string();
        let path = if p == "." {
            at.to_owned()
        } else {
            format!("{at}.{p}")
        };
        vec![err(path, e.into_inner().to_string())]
    })?;
    scenario.validate(limits).map_err(|e| match e {
        ScenarioError::Invalid(fields) => fields
            .into_iter()
            .map(|f| err(format!("{at}.{}", f.path), f.message))
            .collect(),
        other => vec![err(at, other.to_string())],
    })
}

/// The summary figures a study table has a column for, in order (`Summary`'s fields).
pub const TABLE_FIGURES: [&str; 10] = [
    "peak_contact_force_kn",
    "peak_contact_force_x_m",
    "min_contact_force_kn",
    "min_contact_force_x_m",
    "peak_aba_m_per_s2",
    "peak_aba_x_m",
    "loss_of_contact",
    "loss_of_contact_ms",
    "peak_frequency_hz",
    "static_load_kn",
];

/// The figures plotted against every axis.
pub const PLOTTED_FIGURES: [&str; 2] = ["peak_aba_m_per_s2", "peak_contact_force_kn"];

/// How one case ended.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseOutcome {
    pub coordinates: Vec<f64>,
    /// Its summary (`Summary` as JSON) when it ran.
    pub summary: Option<Value>,
    /// Why it did not.
    pub error: Option<String>,
}

/// The study table as JSON: `{columns, rows}`, one row per case: its index, its value on
/// every axis, `ok`, every figure of [`TABLE_FIGURES`] (null for a failed case) and its
/// error.
pub fn table_json(axes: &[String], cases: &[CaseOutcome]) -> Value {
    let mut columns: Vec<Value> = vec![json!("case")];
    columns.extend(axes.iter().map(|a| json!(a)));
    columns.push(json!("ok"));
    columns.extend(TABLE_FIGURES.iter().map(|f| json!(f)));
    columns.push(json!("error"));
    let rows: Vec<Value> = cases
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut row = vec![json!(i)];
            row.extend(c.coordinates.iter().map(|x| json!(x)));
            row.push(json!(c.summary.is_some()));
            for f in TABLE_FIGURES {
                row.push(
                    c.summary
                        .as_ref()
                        .and_then(|s| s.get(f))
                        .cloned()
                        .unwrap_or(Value::Null),
                );
            }
            row.push(c.error.as_ref().map_or(Value::Null, |e| json!(e)));
            Value::Array(row)
        })
        .collect();
    json!({ "columns": columns, "rows": rows })
}

/// The study table as CSV: the columns of [`table_json`], empty cells for nulls.
pub fn table_csv(table: &Value) -> String {
    let cell = |v: &Value| match v {
        Value::Null => String::new(),
        Value::String(s) if s.contains([',', '"', '\n', '\r']) => {
            format!("\"{}\"", s.replace('"', "\"\""))
        }
        Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    let line = |vs: &[Value]| vs.iter().map(cell).collect::<Vec<_>>().join(",");
    let mut out = String::new();
    if let Some(cols) = table["columns"].as_array() {
        out.push_str(&line(cols));
        out.push('\n');
    }
    for r in table["rows"].as_array().into_iter().flatten() {
        out.push_str(&line(r.as_array().map_or(&[][..], Vec::as_slice)));
        out.push('\n');
    }
    out
}

/// One line of a plot: the other axes' values, and its (x, y) points.
type PlotLine = (Vec<f64>, Vec<(f64, f64)>);

/// The series of the summary plots: for every axis and every figure of
/// [`PLOTTED_FIGURES`], one line per combination of the other axes' values: the axis's
/// values in increasing order against the figure (cases that failed left out).
pub fn plots(axes: &[String], cases: &[CaseOutcome]) -> Value {
    let mut out = Vec::new();
    for (a, axis) in axes.iter().enumerate() {
        for figure in PLOTTED_FIGURES {
            // Groups by the other coordinates, in the order they first appear.
            let mut groups: Vec<PlotLine> = Vec::new();
            for c in cases {
                let Some(y) = c
                    .summary
                    .as_ref()
                    .and_then(|s| s.get(figure))
                    .and_then(Value::as_f64)
                else {
                    continue;
                };
                let others: Vec<f64> = c
                    .coordinates
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != a)
                    .map(|(_, x)| *x)
                    .collect();
                let x = c.coordinates[a];
                match groups.iter_mut().find(|(o, _)| {
                    o.iter()
                        .zip(&others)
                        .all(|(p, q)| p.to_bits() == q.to_bits())
                }) {
                    Some((_, pts)) => pts.push((x, y)),
                    None => groups.push((others, vec![(x, y)])),
                }
            }
            let lines: Vec<Value> = groups
                .into_iter()
                .map(|(others, mut pts)| {
                    pts.sort_by(|p, q| p.0.total_cmp(&q.0));
                    let names: Map<String, Value> = axes
                        .iter()
                        .enumerate()
                        .filter(|(j, _)| *j != a)
                        .map(|(_, n)| n.clone())
                        .zip(others.iter().map(|x| json!(x)))
                        .collect();
                    json!({
                        "others": names,
                        "x": pts.iter().map(|p| p.0).collect::<Vec<_>>(),
                        "y": pts.iter().map(|p| p.1).collect::<Vec<_>>(),
                    })
                })
                .collect();
            out.push(json!({ "axis": axis, "figure": figure, "lines": lines }));
        }
    }
    Value::Array(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(v: Value) -> GridSpec {
        serde_json::from_value(v).expect("spec")
    }

    /// The cartesian product, last axis fastest, each case's field set to its value and
    /// every other field the base's (a property against a hand-built product).
    #[test]
    fn axes_expand_to_their_cartesian_product() {
        let s = spec(json!({
            "base": {"speed_kmh": 100.0},
            "axes": [
                {"path": "surface.squats[0].depth_mm", "values": [0.2, 0.8]},
                {"path": "track.pad_stiffness_mn_per_m", "from": 100.0, "to": 500.0, "steps": 3}
            ]
        }));
        let cases = expand(&s, &RunLimits::default(), 100).expect("cases");
        let want: Vec<Vec<f64>> = [0.2, 0.8]
            .iter()
            .flat_map(|d| [100.0, 300.0, 500.0].map(|k| vec![*d, k]))
            .collect();
        let got: Vec<Vec<f64>> = cases.iter().map(|c| c.coordinates.clone()).collect();
        assert_eq!(got, want);
        for c in &cases {
            assert_eq!(c.scenario["speed_kmh"], 100.0);
            assert_eq!(
                c.scenario["surface"]["squats"][0]["depth_mm"],
                c.coordinates[0]
            );
            assert_eq!(
                c.scenario["track"]["pad_stiffness_mn_per_m"],
                c.coordinates[1]
            );
            let back: Scenario = serde_json::from_value(c.scenario.clone()).expect("scenario");
            assert_eq!(back.speed_kmh.to_bits(), 100.0f64.to_bits());
        }
    }

    /// Every bad axis and every invalid case is named; too many cases are refused
    /// before any is built.
    #[test]
    fn bad_axes_and_cases_are_each_named() {
        let s = spec(json!({"axes": [
            {"path": "no_such_field", "values": [1.0]},
            {"path": "track", "values": [1.0]},
            {"path": "speed_kmh", "values": [1.0], "from": 1.0, "to": 2.0, "steps": 2},
            {"path": "static_load_kn", "from": 1.0, "to": 2.0, "steps": 1},
            {"path": "speed_kmh", "values": [80.0]}
        ]}));
        let e = expand(&s, &RunLimits::default(), 100).expect_err("bad axes");
        let paths: Vec<&str> = e.iter().map(|f| f.path.as_str()).collect();
        assert_eq!(
            paths,
            [
                "axes[0].path",
                "axes[1].path",
                "axes[2]",
                "axes[3].steps",
                "axes[4].path"
            ]
        );
        let s = spec(json!({"axes": [{"path": "speed_kmh", "values": [80.0, -5.0, 900.0]}]}));
        let e = expand(&s, &RunLimits::default(), 100).expect_err("bad cases");
        assert_eq!(e.len(), 2, "{e:?}");
        assert!(
            e[0].path.starts_with("case[1] (speed_kmh = -5).speed_kmh"),
            "{e:?}"
        );
        assert!(
            e[1].path.starts_with("case[2] (speed_kmh = 900).speed_kmh"),
            "{e:?}"
        );
        let s = spec(json!({"axes": [
            {"path": "speed_kmh", "from": 40.0, "to": 160.0, "steps": 1000},
            {"path": "static_load_kn", "from": 50.0, "to": 100.0, "steps": 1000}
        ]}));
        let e = expand(&s, &RunLimits::default(), 10_000).expect_err("too many");
        assert_eq!(e[0].path, "axes");
        assert!(e[0].message.contains("1000000 cases"), "{e:?}");
        let s = spec(json!({"cases": [{}, {"speed_kmh": "x"}]}));
        let e = expand(&s, &RunLimits::default(), 10).expect_err("explicit");
        assert_eq!(e[0].path, "cases[1].speed_kmh");
    }

    /// Truth: hand-written outcomes. The table has a row per case with its coordinates
    /// and figures (nulls for a failed case), the CSV the same cells; each plot line
    /// holds one combination of the other axes, sorted along its axis, failures out.
    #[test]
    fn the_table_and_the_plots_hold_every_case() {
        let axes = vec!["a".to_owned(), "b".to_owned()];
        let ok = |a: f64, b: f64| CaseOutcome {
            coordinates: vec![a, b],
            summary: Some(json!({"peak_aba_m_per_s2": a * 10.0 + b, "peak_contact_force_kn": b})),
            error: None,
        };
        let cases = vec![
            ok(2.0, 1.0),
            ok(1.0, 1.0),
            CaseOutcome {
                coordinates: vec![1.0, 2.0],
                summary: None,
                error: Some("solver, failed".into()),
            },
            ok(2.0, 2.0),
        ];
        let t = table_json(&axes, &cases);
        assert_eq!(t["rows"].as_array().map(Vec::len), Some(4));
        assert_eq!(t["columns"][1], "a");
        assert_eq!(t["rows"][2][3], false);
        let csv = table_csv(&t);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 5);
        assert!(lines[3].starts_with("2,1.0,2.0,false,,"), "{}", lines[3]);
        assert!(lines[3].ends_with(",\"solver, failed\""), "{}", lines[3]);
        let p = plots(&axes, &cases);
        // Against a, the peak ABA: b = 1 → a 1, 2; b = 2 → a 2 only (a = 1 failed).
        let aba_a = &p[0];
        assert_eq!(
            (aba_a["axis"].as_str(), aba_a["figure"].as_str()),
            (Some("a"), Some("peak_aba_m_per_s2"))
        );
        assert_eq!(
            aba_a["lines"][0],
            json!({"others": {"b": 1.0}, "x": [1.0, 2.0], "y": [11.0, 21.0]})
        );
        assert_eq!(
            aba_a["lines"][1],
            json!({"others": {"b": 2.0}, "x": [2.0], "y": [22.0]})
        );
        assert_eq!(p.as_array().map(Vec::len), Some(4));
    }
}
