//! The format's limits: sizes, channel counts and findings per file stay bounded
//! whatever a file claims, and each refusal names the file and the limit.

use bundle::fixture::{FixtureSpec, wav_bytes};
use bundle::{Location, Reason, SampleFormat, WarningKind};

use crate::support::{accepted, errors, field, only, row};

#[test]
fn a_trip_json_with_more_channels_than_the_limit_is_refused_at_its_channel_list() {
    let spec = FixtureSpec::default();
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    let one = v["channels"][0].clone();
    let many: Vec<serde_json::Value> = (0..=bundle::MAX_CHANNELS)
        .map(|i| {
            let mut c = one.clone();
            c["name"] = serde_json::json!(format!("c{i}"));
            c
        })
        .collect();
    v["channels"] = serde_json::Value::Array(many);
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    let e = errors(&mut m);
    let i = only(&e, "trip.json");
    assert_eq!(i.at, field("channels"));
    assert!(
        matches!(&i.reason, Reason::Invalid { expected, .. } if expected.contains(&bundle::MAX_CHANNELS.to_string())),
        "{i:?}"
    );
}

#[test]
fn a_wav_header_claiming_more_channels_than_the_limit_is_unsupported() {
    let spec = FixtureSpec::default();
    // 65 channels, and 32 767 (the most a 16-bit block align allows at 16 bits).
    for channels in [bundle::MAX_CHANNELS as u16 + 1, 32_767] {
        let wav = wav_bytes(
            SampleFormat::Pcm16,
            false,
            channels,
            2000,
            &vec![0.0; usize::from(channels) * 2],
        );
        let mut m = spec.build();
        m.insert("aba.wav", wav);
        let e = errors(&mut m);
        let i = only(&e, "aba.wav");
        assert!(
            matches!(&i.reason, Reason::WavUnsupported { detail } if detail.contains(&format!("{channels} channels"))),
            "{i:?}"
        );
    }
}

#[test]
fn text_files_over_their_limits_are_refused_before_parsing() {
    let spec = FixtureSpec::default();
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    v["notes"] =
        serde_json::json!("x".repeat(usize::try_from(bundle::MAX_TRIP_JSON_BYTES).expect("fits")));
    let cases = [
        (
            "trip.json",
            v.to_string().into_bytes(),
            bundle::MAX_TRIP_JSON_BYTES,
        ),
        (
            "defects.csv",
            // A valid header, then a comment-free padding row beyond the limit.
            format!(
                "{}{}\n",
                spec.defects_csv(),
                "y".repeat(usize::try_from(bundle::MAX_DEFECTS_CSV_BYTES).expect("fits"))
            )
            .into_bytes(),
            bundle::MAX_DEFECTS_CSV_BYTES,
        ),
    ];
    for (name, bytes, limit) in cases {
        assert!(bytes.len() as u64 > limit);
        let mut m = spec.build();
        m.insert(name, bytes);
        let e = errors(&mut m);
        let i = only(&e, name);
        assert_eq!(i.at, Location::File);
        assert!(
            matches!(&i.reason, Reason::Invalid { expected, .. } if *expected == format!("at most {limit} bytes")),
            "{i:?}"
        );
    }
    // Each limit is the role's: trip.json's is not the CSVs'.
    assert_eq!(
        bundle::max_text_file_bytes("trip.json"),
        Some(bundle::MAX_TRIP_JSON_BYTES)
    );
    assert_eq!(
        bundle::max_text_file_bytes("position.csv"),
        Some(bundle::MAX_POSITION_CSV_BYTES)
    );
    assert_eq!(bundle::max_text_file_bytes("aba.wav"), None);
}

#[test]
fn unknown_trip_fields_are_named_up_to_a_limit_then_counted() {
    let spec = FixtureSpec::default();
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    let n = 1000;
    for k in 0..n {
        v[format!("extra_{k:04}")] = serde_json::json!(k);
    }
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    let (b, _) = accepted(&mut m);
    let ignored: Vec<_> = b
        .warnings
        .iter()
        .filter_map(|w| match &w.kind {
            WarningKind::IgnoredField { name } if w.file == "trip.json" => Some(name.as_str()),
            _ => None,
        })
        .collect();
    // 20 by name (serde_json's map is ordered by key), then one counting the other 980.
    assert_eq!(ignored.len(), 21, "{ignored:?}");
    assert_eq!(ignored[0], "extra_0000");
    assert_eq!(ignored[19], "extra_0019");
    assert_eq!(ignored[20], format!("and {} more", n - 20));
}

#[test]
fn a_duplicate_defect_id_after_many_rows_names_its_first_line() {
    let spec = FixtureSpec::default();
    let mut csv = String::from("id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n");
    let rows = 50_000;
    for k in 0..rows {
        csv.push_str(&format!("D{k},5510,12.{:04},left,weld,,,,\n", k % 10_000));
    }
    // A repeat of the id on line 2 (the first row), as the last row.
    csv.push_str("D0,5510,12.3000,left,weld,,,,\n");
    let mut m = spec.build();
    m.insert("defects.csv", csv);
    let e = errors(&mut m);
    let i = only(&e, "defects.csv");
    assert_eq!(i.at, row(rows + 2, Some("id")));
    assert!(
        matches!(&i.reason, Reason::Duplicate { what, name } if what.contains("first on line 2") && name == "D0"),
        "{i:?}"
    );
}

#[test]
fn a_scale_outside_f32_range_is_refused_at_its_field() {
    for bad in [1e39, -1e39, 1e-50] {
        let spec = FixtureSpec::default();
        let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
        v["channels"][1]["scale"] = serde_json::json!(bad);
        let mut m = spec.build();
        m.insert("trip.json", v.to_string());
        let e = errors(&mut m);
        let i = only(&e, "trip.json");
        assert_eq!(i.at, field("channels[1].scale"), "{bad}");
        assert!(matches!(i.reason, Reason::Invalid { .. }), "{i:?}");
    }
}

#[test]
fn finite_samples_that_overflow_once_scaled_are_located() {
    // 1e30 (a finite float32 WAV value) × a scale of 1e10 exceeds f32::MAX ≈ 3.4e38.
    let spec = FixtureSpec {
        sample_format: SampleFormat::Float32,
        ..FixtureSpec::default()
    };
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    v["channels"][3]["scale"] = serde_json::json!(1e10);
    let n = spec.n_frames();
    let mut data: Vec<f64> = (0..n)
        .flat_map(|f| (0..4).map(move |c| (c, f)))
        .map(|(c, f)| spec.wav_value(c, f))
        .collect();
    data[321 * 4 + 3] = 1e30;
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    m.insert(
        "aba.wav",
        wav_bytes(SampleFormat::Float32, false, 4, spec.sample_rate_hz, &data),
    );
    let e = errors(&mut m);
    let i = only(&e, "aba.wav");
    assert_eq!(
        i.at,
        Location::Sample {
            frame: 321,
            channel: 3
        }
    );
    assert_eq!(i.reason, Reason::NonFiniteSample { count: 1 });
}
