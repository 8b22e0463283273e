//! `trip.json`: metadata and channel layout.
//!
//! Parsed field by field from a JSON value (rather than by a strict serde
//! derive) so that every offending field is reported, not only the first.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::issue::{Issue, Location, Reason, Warning, WarningKind};

/// The only format this crate reads.
pub const FORMAT: &str = "smw-trip/1";
/// File name of the metadata.
pub const TRIP_FILE: &str = "trip.json";

/// Vehicle running direction relative to its forward end (the end of axle 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// Forward end leading.
    Forward,
    /// Running backwards.
    Reverse,
}

/// Side of the vehicle, seen facing its forward end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// Vehicle left.
    Left,
    /// Vehicle right.
    Right,
}

/// Measurement axis. Vertical is positive upwards, lateral positive towards
/// the vehicle's left.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// Positive upwards.
    Vertical,
    /// Positive towards the vehicle's left.
    Lateral,
}

/// One WAV channel's meaning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Channel {
    /// Unique name, e.g. `ab1l_v`.
    pub name: String,
    /// Axle number, 1 = forward end.
    pub axle: u32,
    /// Vehicle side.
    pub side: Side,
    /// Axis.
    pub axis: Axis,
    /// Axle position along the vehicle relative to the position reference
    /// point, m, positive towards the forward end.
    pub offset_m: f64,
    /// Always `m/s^2`.
    pub unit: String,
    /// m/s² per WAV unit (PCM scaled to [-1, 1)). Finite, non-zero.
    pub scale: f64,
}

/// `trip.json`, exactly the fields of smw-trip/1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TripJson {
    /// `smw-trip/1`.
    pub format: String,
    /// Vehicle identifier, e.g. `SMW`.
    pub vehicle: String,
    /// RFC 3339 timestamp of the first sample, as given.
    pub recorded_at: String,
    /// Sampling rate, Hz (integer, as in the WAV header).
    pub sample_rate_hz: u32,
    /// Running direction of the vehicle.
    pub orientation: Orientation,
    /// `channels[i]` describes WAV channel `i`.
    pub channels: Vec<Channel>,
    /// Free text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub notes: Option<String>,
}

const TOP_FIELDS: [&str; 7] = [
    "format",
    "vehicle",
    "recorded_at",
    "sample_rate_hz",
    "orientation",
    "channels",
    "notes",
];
const CHANNEL_FIELDS: [&str; 7] = ["name", "axle", "side", "axis", "offset_m", "unit", "scale"];
/// Unknown fields of one object warned about by name; the rest are counted.
const MAX_IGNORED_FIELDS: usize = 20;

struct Ctx<'a> {
    issues: &'a mut Vec<Issue>,
}

impl Ctx<'_> {
    fn push(&mut self, path: &str, reason: Reason) {
        self.issues.push(Issue::new(
            TRIP_FILE,
            Location::Field {
                path: path.to_owned(),
            },
            reason,
        ));
    }

    fn invalid(&mut self, path: &str, v: &Value, expected: &str) {
        let found = crate::text::excerpt(&v.to_string());
        self.push(
            path,
            Reason::Invalid {
                found,
                expected: expected.to_owned(),
            },
        );
    }

    fn get<'v>(&mut self, obj: &'v Map<String, Value>, path: &str, key: &str) -> Option<&'v Value> {
        let v = obj.get(key);
        if v.is_none() || v.is_some_and(Value::is_null) {
            self.push(path, Reason::Missing);
            return None;
        }
        v
    }

    fn string(&mut self, obj: &Map<String, Value>, path: &str, key: &str) -> Option<String> {
        let v = self.get(obj, path, key)?;
        match v.as_str() {
            Some(s) if !s.trim().is_empty() => match crate::text::control_reason(s, false) {
                Some(r) => {
                    self.push(path, r);
                    None
                }
                None => Some(s.to_owned()),
            },
            Some(_) => {
                self.push(path, Reason::Missing);
                None
            }
            None => {
                self.invalid(path, v, "a non-empty string");
                None
            }
        }
    }

    fn choice<T: Copy>(
        &mut self,
        obj: &Map<String, Value>,
        path: &str,
        key: &str,
        options: &[(&str, T)],
    ) -> Option<T> {
        let v = self.get(obj, path, key)?;
        let found = v
            .as_str()
            .and_then(|s| options.iter().find(|(n, _)| *n == s));
        if found.is_none() {
            let names: Vec<String> = options.iter().map(|(n, _)| format!("\"{n}\"")).collect();
            self.invalid(path, v, &format!("one of {}", names.join(", ")));
        }
        found.map(|(_, t)| *t)
    }

    fn number(&mut self, obj: &Map<String, Value>, path: &str, key: &str) -> Option<f64> {
        let v = self.get(obj, path, key)?;
        match v.as_f64() {
            Some(x) if x.is_finite() => Some(x),
            _ => {
                self.invalid(path, v, "a finite number");
                None
            }
        }
    }

    fn positive_int(&mut self, obj: &Map<String, Value>, path: &str, key: &str) -> Option<u32> {
        let v = self.get(obj, path, key)?;
        // Integral floats (20000.0) are accepted: JSON has one number type.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let int = v.as_u64().or_else(|| {
            v.as_f64()
                .filter(|x| x.fract() == 0.0 && *x >= 0.0 && *x <= f64::from(u32::MAX))
                .map(|x| x as u64)
        });
        match int.and_then(|n| u32::try_from(n).ok()) {
            Some(n) if n > 0 => Some(n),
            _ => {
                self.invalid(path, v, "a positive integer");
                None
            }
        }
    }

    /// A warning per unknown field, the first [`MAX_IGNORED_FIELDS`] of an object by
    /// name and one that counts the rest: the warnings are stored with the trip.
    fn unknown_fields(
        &self,
        obj: &Map<String, Value>,
        prefix: &str,
        known: &[&str],
        w: &mut Vec<Warning>,
    ) {
        let mut unknown = obj.keys().filter(|k| !known.contains(&k.as_str()));
        for k in unknown.by_ref().take(MAX_IGNORED_FIELDS) {
            let path = format!("{prefix}{}", crate::text::excerpt(k));
            w.push(Warning {
                file: TRIP_FILE.to_owned(),
                message: format!("{TRIP_FILE} field `{path}`: not part of {FORMAT}, ignored"),
                at: Location::Field { path },
                kind: WarningKind::IgnoredField {
                    name: crate::text::excerpt(k),
                },
            });
        }
        let more = unknown.count();
        if more > 0 {
            let path = prefix.trim_end_matches('.').to_owned();
            w.push(Warning {
                file: TRIP_FILE.to_owned(),
                message: format!(
                    "{TRIP_FILE}: and {more} more fields{} not part of {FORMAT}, ignored",
                    if path.is_empty() {
                        String::new()
                    } else {
                        format!(" in `{path}`")
                    }
                ),
                at: Location::Field { path },
                kind: WarningKind::IgnoredField {
                    name: format!("and {more} more"),
                },
            });
        }
    }
}

/// Minimal RFC 3339 date-time check: `YYYY-MM-DDTHH:MM:SS[.frac](Z|±HH:MM)`
/// with plausible ranges (no calendar arithmetic; the value is kept as text).
fn is_rfc3339(s: &str) -> bool {
    let b = s.as_bytes();
    let digits = |r: std::ops::Range<usize>| {
        b.get(r.clone())
            .is_some_and(|d| d.iter().all(u8::is_ascii_digit))
    };
    let num = |r: std::ops::Range<usize>| -> u32 {
        s.get(r).and_then(|t| t.parse().ok()).unwrap_or(u32::MAX)
    };
    if b.len() < 20
        || !(digits(0..4)
            && digits(5..7)
            && digits(8..10)
            && digits(11..13)
            && digits(14..16)
            && digits(17..19))
        || b[4] != b'-'
        || b[7] != b'-'
        || !matches!(b[10], b'T' | b't')
        || b[13] != b':'
        || b[16] != b':'
    {
        return false;
    }
    if !((1..=12).contains(&num(5..7))
        && (1..=31).contains(&num(8..10))
        && num(11..13) < 24
        && num(14..16) < 60
        && num(17..19) < 61)
    {
        return false;
    }
    let mut i = 19;
    if b.get(i) == Some(&b'.') {
        i += 1;
        let start = i;
        while b.get(i).is_some_and(u8::is_ascii_digit) {
            i += 1;
        }
        if i == start {
            return false;
        }
    }
    match &b[i..] {
        [b'Z' | b'z'] => true,
        [b'+' | b'-', h1, h2, b':', m1, m2] => {
            [h1, h2, m1, m2].iter().all(|c| c.is_ascii_digit())
                && num(i + 1..i + 3) < 24
                && num(i + 4..i + 6) < 60
        }
        _ => false,
    }
}

/// Parse and validate `trip.json`. Returns every offending field.
pub fn parse_trip(text: &str, warnings: &mut Vec<Warning>) -> Result<TripJson, Vec<Issue>> {
    let mut issues = Vec::new();
    let value: Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(e) => {
            return Err(vec![Issue::new(
                TRIP_FILE,
                Location::File,
                Reason::Json {
                    detail: e.to_string(),
                },
            )]);
        }
    };
    let Some(obj) = value.as_object() else {
        return Err(vec![Issue::new(
            TRIP_FILE,
            Location::File,
            Reason::Invalid {
                found: "non-object".to_owned(),
                expected: "a JSON object".to_owned(),
            },
        )]);
    };
    let mut c = Ctx {
        issues: &mut issues,
    };
    let format = c.string(obj, "format", "format");
    if let Some(f) = &format {
        if f != FORMAT {
            c.push("format", Reason::UnknownFormat { found: f.clone() });
        }
    }
    let vehicle = c.string(obj, "vehicle", "vehicle");
    let recorded_at = c.string(obj, "recorded_at", "recorded_at");
    if let Some(r) = &recorded_at {
        if !is_rfc3339(r) {
            c.invalid(
                "recorded_at",
                &Value::String(r.clone()),
                "an RFC 3339 date-time, e.g. 2026-03-14T09:12:00Z",
            );
        }
    }
    let sample_rate_hz = c.positive_int(obj, "sample_rate_hz", "sample_rate_hz");
    let orientation = c.choice(
        obj,
        "orientation",
        "orientation",
        &[
            ("forward", Orientation::Forward),
            ("reverse", Orientation::Reverse),
        ],
    );
    let notes = match obj.get("notes") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => match crate::text::control_reason(s, true) {
            Some(r) => {
                c.push("notes", r);
                None
            }
            None => Some(s.clone()),
        },
        Some(v) => {
            c.invalid("notes", v, "a string");
            None
        }
    };
    c.unknown_fields(obj, "", &TOP_FIELDS, warnings);

    let mut channels = Vec::new();
    let mut channels_ok = true;
    match c.get(obj, "channels", "channels") {
        None => channels_ok = false,
        Some(Value::Array(list)) if list.is_empty() => {
            c.invalid(
                "channels",
                &Value::Array(Vec::new()),
                "a non-empty array of channels",
            );
            channels_ok = false;
        }
        Some(Value::Array(list)) if list.len() > crate::MAX_CHANNELS => {
            c.invalid(
                "channels",
                &Value::String(format!("{} channels", list.len())),
                &format!("at most {} channels", crate::MAX_CHANNELS),
            );
            channels_ok = false;
        }
        Some(Value::Array(list)) => {
            let mut names = std::collections::HashSet::new();
            for (i, ch) in list.iter().enumerate() {
                let p = |k: &str| format!("channels[{i}].{k}");
                let Some(o) = ch.as_object() else {
                    c.invalid(&format!("channels[{i}]"), ch, "a channel object");
                    channels_ok = false;
                    continue;
                };
                let name = c.string(o, &p("name"), "name");
                if let Some(n) = &name {
                    if !names.insert(n.clone()) {
                        c.push(
                            &p("name"),
                            Reason::Duplicate {
                                what: "channel name".to_owned(),
                                name: n.clone(),
                            },
                        );
                    }
                }
                let axle = c.positive_int(o, &p("axle"), "axle");
                let side = c.choice(
                    o,
                    &p("side"),
                    "side",
                    &[("left", Side::Left), ("right", Side::Right)],
                );
                let axis = c.choice(
                    o,
                    &p("axis"),
                    "axis",
                    &[("vertical", Axis::Vertical), ("lateral", Axis::Lateral)],
                );
                let offset_m = c.number(o, &p("offset_m"), "offset_m");
                let unit = c.string(o, &p("unit"), "unit");
                if let Some(u) = &unit {
                    if u != "m/s^2" {
                        c.invalid(&p("unit"), &Value::String(u.clone()), "\"m/s^2\"");
                    }
                }
                let scale = c.number(o, &p("scale"), "scale");
                // The samples are scaled in f32: a scale that f32 rounds to 0 or ∞ is
                // as unusable as 0.
                #[allow(clippy::cast_possible_truncation)]
                let scale = scale.filter(|&s| {
                    let ok = (s as f32).is_normal();
                    if !ok {
                        c.invalid(
                            &p("scale"),
                            &serde_json::json!(s),
                            "a non-zero number within f32 range (1.2e-38 to 3.4e38 in magnitude)",
                        );
                    }
                    ok
                });
                c.unknown_fields(o, &format!("channels[{i}]."), &CHANNEL_FIELDS, warnings);
                match (name, axle, side, axis, offset_m, unit, scale) {
                    (
                        Some(name),
                        Some(axle),
                        Some(side),
                        Some(axis),
                        Some(offset_m),
                        Some(unit),
                        Some(scale),
                    ) => {
                        channels.push(Channel {
                            name,
                            axle,
                            side,
                            axis,
                            offset_m,
                            unit,
                            scale,
                        });
                    }
                    _ => channels_ok = false,
                }
            }
        }
        Some(v) => {
            c.invalid("channels", v, "a non-empty array of channels");
            channels_ok = false;
        }
    }
    match (format, vehicle, recorded_at, sample_rate_hz, orientation) {
        (
            Some(format),
            Some(vehicle),
            Some(recorded_at),
            Some(sample_rate_hz),
            Some(orientation),
        ) if issues.is_empty() && channels_ok => Ok(TripJson {
            format,
            vehicle,
            recorded_at,
            sample_rate_hz,
            orientation,
            channels,
            notes,
        }),
        _ => Err(issues),
    }
}

#[cfg(test)]
mod tests {
    use super::is_rfc3339;

    /// Truth: RFC 3339 §5.6 grammar examples and near misses.
    #[test]
    fn rfc3339_grammar() {
        for ok in [
            "2026-03-14T09:12:00Z",
            "1985-04-12T23:20:50.52Z",
            "1996-12-19T16:39:57-08:00",
        ] {
            assert!(is_rfc3339(ok), "{ok}");
        }
        for bad in [
            "2026-03-14",
            "2026-13-14T09:12:00Z",
            "2026-03-14 09:12:00",
            "2026-03-14T09:12:00",
            "2026-03-14T09:12:00.Z",
        ] {
            assert!(!is_rfc3339(bad), "{bad}");
        }
    }
}
