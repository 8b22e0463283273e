//! Fuzzing of `trip.json` (see `fuzz.rs` for the properties).

use super::wav::trip_json;
use super::*;

/// A step into a JSON value.
#[derive(Debug, Clone, PartialEq)]
enum Step {
    Key(String),
    At(usize),
}

/// Every path of `v` in pre-order (the root is the empty path).
fn paths(v: &Value, here: &mut Vec<Step>, out: &mut Vec<Vec<Step>>) {
    out.push(here.clone());
    match v {
        Value::Object(o) => {
            for (k, x) in o {
                here.push(Step::Key(k.clone()));
                paths(x, here, out);
                here.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                here.push(Step::At(i));
                paths(x, here, out);
                here.pop();
            }
        }
        _ => {}
    }
}

fn get_mut<'v>(v: &'v mut Value, path: &[Step]) -> Option<&'v mut Value> {
    path.iter().try_fold(v, |v, s| match s {
        Step::Key(k) => v.get_mut(k),
        Step::At(i) => v.get_mut(*i),
    })
}

/// JSON values that break the trip's fields.
fn json_extreme() -> impl Strategy<Value = Value> {
    select(vec![
        Value::Null,
        json!(true),
        json!(0),
        json!(-0.0),
        json!(1),
        json!(-1),
        json!(0.5),
        json!(2000.0),
        json!(2000.5),
        json!(1e308),
        json!(-1e308),
        json!(5e-324),
        json!(1.1e-38),
        json!(3.5e38),
        json!(u64::MAX),
        json!(i64::MIN),
        json!(4_294_967_296u64),
        json!(4_294_967_295u64),
        json!(""),
        json!(" "),
        json!("\u{0}"),
        json!("a\u{1b}b"),
        json!("m/s^2"),
        json!("left"),
        json!("lateral"),
        json!("forward"),
        json!("smw-trip/1"),
        json!("2026-03-14T09:12:00Z"),
        json!("2026-02-30T25:61:61Z"),
        json!("2026-03-14T09:12:00.Z"),
        json!("9999-12-31T23:59:60.999999999+23:59"),
        json!([]),
        json!({}),
        json!([{}]),
        json!("x".repeat(300)),
        json!("𝄞".repeat(30)),
    ])
}

#[derive(Debug, Clone)]
enum JsonEdit {
    Set(Index, Value),
    Remove(Index),
    Rename(Index, &'static str),
    /// The channel list repeated up to `n` entries (past the 64-channel limit, too).
    Channels(usize),
    /// A value wrapped in `depth` arrays.
    Nest(Index, usize),
}

fn json_edit() -> impl Strategy<Value = JsonEdit> {
    prop_oneof![
        6 => (any::<Index>(), json_extreme()).prop_map(|(i, v)| JsonEdit::Set(i, v)),
        2 => any::<Index>().prop_map(JsonEdit::Remove),
        1 => (any::<Index>(), select(vec!["name", "scale", "channels", "format", "x", "", "\u{0}"]))
            .prop_map(|(i, k)| JsonEdit::Rename(i, k)),
        1 => select(vec![0usize, 1, 2, 63, 64, 65, 200]).prop_map(JsonEdit::Channels),
        1 => (any::<Index>(), select(vec![1usize, 5, 127, 200]))
            .prop_map(|(i, d)| JsonEdit::Nest(i, d)),
    ]
}

fn apply_json(mut v: Value, edits: &[JsonEdit]) -> Value {
    for e in edits {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        match e {
            JsonEdit::Set(i, x) => {
                if let Some(t) = get_mut(&mut v, &all[pos(i, all.len())]) {
                    *t = x.clone();
                }
            }
            JsonEdit::Remove(i) | JsonEdit::Rename(i, _) => {
                let p = &all[pos(i, all.len())];
                let Some((last, parent)) = p.split_last() else {
                    continue;
                };
                let Some(parent) = get_mut(&mut v, parent) else {
                    continue;
                };
                match (parent, last) {
                    (Value::Object(o), Step::Key(k)) => {
                        if let Some(x) = o.remove(k)
                            && let JsonEdit::Rename(_, to) = e
                        {
                            o.insert((*to).to_owned(), x);
                        }
                    }
                    (Value::Array(a), Step::At(k)) if *k < a.len() => {
                        a.remove(*k);
                    }
                    _ => {}
                }
            }
            JsonEdit::Channels(n) => {
                if let Some(Value::Array(a)) = v.get_mut("channels") {
                    let one = a.first().cloned().unwrap_or(Value::Null);
                    let mut list: Vec<Value> = a.iter().cloned().cycle().take(*n).collect();
                    if list.is_empty() && *n > 0 {
                        list = vec![one; *n];
                    }
                    for (k, c) in list.iter_mut().enumerate() {
                        if let Some(o) = c.as_object_mut() {
                            o.insert("name".into(), json!(format!("c{k}")));
                        }
                    }
                    *a = list;
                }
            }
            JsonEdit::Nest(i, depth) => {
                if let Some(t) = get_mut(&mut v, &all[pos(i, all.len())]) {
                    for _ in 0..*depth {
                        *t = Value::Array(vec![t.take()]);
                    }
                }
            }
        }
    }
    v
}

/// `parse_trip` of `text` checked: a rejection is located; an accepted trip keeps the
/// format's rules and parses to itself once serialised.
pub(super) fn trip_checked(text: &str) -> Result<Option<bundle::TripJson>, TestCaseError> {
    let files = Contents::from([("trip.json".to_owned(), text.as_bytes().to_vec())]);
    let mut w = Vec::new();
    match bundle::parse_trip(text, &mut w) {
        Ok(t) => {
            warnings_named(&w)?;
            prop_assert_eq!(t.format.as_str(), bundle::FORMAT);
            prop_assert!(!t.channels.is_empty() && t.channels.len() <= bundle::MAX_CHANNELS);
            prop_assert!(t.sample_rate_hz > 0);
            let mut names: Vec<&str> = t.channels.iter().map(|c| c.name.as_str()).collect();
            names.sort_unstable();
            names.dedup();
            prop_assert_eq!(names.len(), t.channels.len(), "duplicate channel names");
            #[allow(clippy::cast_possible_truncation)]
            let scales_ok = t.channels.iter().all(|c| {
                (c.scale as f32).is_normal()
                    && c.offset_m.is_finite()
                    && c.unit == "m/s^2"
                    && c.axle > 0
            });
            prop_assert!(scales_ok);
            // Valid stays valid: the parsed trip written out parses to itself.
            let again =
                serde_json::to_string(&t).map_err(|e| TestCaseError::fail(e.to_string()))?;
            let back = bundle::parse_trip(&again, &mut Vec::new());
            prop_assert_eq!(back.as_ref(), Ok(&t));
            Ok(Some(t))
        }
        Err(issues) => {
            check_rejection(&issues, &files)?;
            prop_assert!(issues.iter().all(|i| i.file == "trip.json"));
            Ok(None)
        }
    }
}

fn base_trip() -> Value {
    serde_json::from_str(&FixtureSpec::default().trip_json()).unwrap_or(Value::Null)
}

/// Bad values for each channel field, each certain to be refused.
fn bad_channel_value(field: &str) -> Vec<Value> {
    match field {
        "name" => vec![
            json!(""),
            json!("  "),
            json!(7),
            json!("a\u{0}b"),
            Value::Null,
        ],
        "axle" => vec![
            json!(0),
            json!(-1),
            json!(1.5),
            json!(4_294_967_296u64),
            json!("1"),
        ],
        "side" => vec![json!("Left"), json!(""), json!(1), json!("centre")],
        "axis" => vec![json!("longitudinal"), json!(null), json!([])],
        "offset_m" => vec![json!("1.25"), json!(null), json!({})],
        "unit" => vec![json!("g"), json!("m/s²"), json!("")],
        "scale" => vec![
            json!(0),
            json!(-0.0),
            json!(1e39),
            json!(-1e39),
            json!(1e-50),
            json!("1"),
        ],
        _ => vec![],
    }
}

/// A trip.json with JSON edits, written compact or pretty, then text edits: never a
/// panic, a located refusal or a valid trip (the unedited one is valid).
fn trip_edited(je: &[JsonEdit], te: &[TextEdit], pretty: bool) -> Result<(), TestCaseError> {
    let v = apply_json(base_trip(), je);
    let s = if pretty {
        serde_json::to_string_pretty(&v)
    } else {
        serde_json::to_string(&v)
    }
    .map_err(|e| TestCaseError::fail(e.to_string()))?;
    let b = apply_text(s.into_bytes(), te);
    let accepted = trip_checked(&String::from_utf8_lossy(&b))?;
    if je.is_empty() && te.is_empty() {
        prop_assert!(accepted.is_some(), "the unedited trip was refused");
    }
    Ok(())
}

/// A certainly bad value in field `field` of channel `i` of `n` is refused at that path.
fn bad_channel_field_is_named(
    n: usize,
    i: usize,
    field: &str,
    which: &Index,
) -> Result<(), TestCaseError> {
    let mut v: Value = serde_json::from_str(&trip_json(n, 500, 1.0))
        .map_err(|e| TestCaseError::fail(e.to_string()))?;
    let bad = bad_channel_value(field);
    v["channels"][i][field] = bad[pos(which, bad.len())].clone();
    let text = v.to_string();
    prop_assert!(trip_checked(&text)?.is_none(), "accepted: {}", text);
    let issues = bundle::parse_trip(&text, &mut Vec::new())
        .err()
        .unwrap_or_default();
    let path = format!("channels[{i}].{field}");
    prop_assert!(
        issues
            .iter()
            .any(|x| x.at == Location::Field { path: path.clone() }),
        "{} not named: {:#?}",
        path,
        issues
    );
    Ok(())
}

proptest! {
    #![proptest_config(config(2048))]

    #[test]
    fn trip_of_arbitrary_text(text in any::<String>()) {
        let _verdict = trip_checked(&text)?;
    }

    /// Fields set to extremes, removed, renamed, nested 200 deep, the channel list grown
    /// past the limit; then text edits (`1e309`, …).
    #[test]
    fn trip_of_edited_documents(
        je in vec(json_edit(), 0..4), te in vec(text_edit(), 0..3), pretty in any::<bool>(),
    ) {
        trip_edited(&je, &te, pretty)?;
    }

    #[test]
    fn a_bad_channel_field_is_refused_at_its_path(
        n in 1usize..=6, at in any::<Index>(), field in select(TRIP_CHANNEL.to_vec()),
        which in any::<Index>(),
    ) {
        bad_channel_field_is_named(n, pos(&at, n), field, &which)?;
    }
}
