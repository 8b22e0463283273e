//! The smw-trip/1 contract: valid bundles decode to the truth the fixture
//! generator wrote, and every validation rule rejects with its own error
//! (file + row/field/frame + reason).

#[path = "bundle/fuzz.rs"]
mod fuzz;
#[path = "bundle/limits.rs"]
mod limits;
#[path = "bundle/sources.rs"]
mod sources;
#[path = "bundle/store.rs"]
mod store;
mod support;
#[path = "bundle/trajectory.rs"]
mod trajectory;

use std::io::Cursor;

use bundle::fixture::{FixtureSpec, TarEntry, tar_of, ustar, wav_bytes};
use bundle::{
    BundleError, DefectKind, Location, MemorySource, Rail, Reason, SampleFormat, Severity,
    TarSource, WarningKind,
};
use support::{accepted, errors, field, only, row};

// ---------------------------------------------------------------- valid bundles

/// Truth: the generator's analytic sine values × scale. Float32 is exact to
/// f32 rounding (tolerance 1e-6 m/s²).
#[test]
fn valid_float_bundle_streams_channels_in_m_s2() {
    let spec = FixtureSpec::default();
    let (b, out) = accepted(&mut spec.build());
    assert_eq!(b.n_frames as usize, spec.n_frames());
    assert!((b.duration_s - spec.duration_s).abs() < 1e-12);
    assert_eq!(b.trip.channels.len(), 4);
    assert_eq!(b.wav_format.sample_format, SampleFormat::Float32);
    assert_eq!(out.len(), 4);
    for (c, ch) in out.iter().enumerate() {
        assert_eq!(ch.len(), spec.n_frames());
        for (f, v) in ch.iter().enumerate() {
            assert!((f64::from(*v) - spec.wav_value(c, f) * spec.scale()).abs() < 1e-6);
        }
    }
    assert!(b.warnings.is_empty(), "{:#?}", b.warnings);
    // Fix units: km → m, km/h → m/s.
    assert!((b.fixes[0].chainage_m - 12_345.0).abs() < 1e-6);
    assert!((b.fixes[0].speed_m_s - 80.0 / 3.6).abs() < 1e-9);
    let d = b.defects.expect("defects.csv present");
    assert_eq!(d.len(), 3);
    assert_eq!(
        (d[0].rail, d[0].kind, d[0].severity),
        (Rail::Right, DefectKind::Squat, Some(Severity::Severe))
    );
    assert!((d[0].depth_m.expect("depth") - 0.0011).abs() < 1e-12);
    assert_eq!(
        (d[2].kind, d[2].severity, d[2].depth_m),
        (DefectKind::InsulatedJoint, None, None)
    );
}

/// Truth: PCM quantisation of the same sines, value = round(x·2^(b−1)) / 2^(b−1)
/// × scale; tolerance one LSB × scale. Covers plain and extensible fmt chunks.
#[test]
fn pcm_and_extensible_formats_decode_to_the_same_signal() {
    for (sf, lsb) in [
        (SampleFormat::Pcm16, 1.0 / 32_768.0),
        (SampleFormat::Pcm24, 1.0 / 8_388_608.0),
        (SampleFormat::Pcm32, 1.0 / 2_147_483_648.0),
        (SampleFormat::Float32, 1e-7),
    ] {
        for extensible in [false, true] {
            let spec = FixtureSpec {
                sample_format: sf,
                extensible,
                channels: 2,
                ..FixtureSpec::default()
            };
            let (b, out) = accepted(&mut spec.build());
            assert_eq!(b.wav_format.sample_format, sf);
            for (c, ch) in out.iter().enumerate() {
                for (f, v) in ch.iter().enumerate() {
                    let truth = spec.wav_value(c, f) * spec.scale();
                    assert!(
                        (f64::from(*v) - truth).abs() <= lsb * spec.scale() + 1e-5,
                        "{sf:?} ext={extensible} ch {c} frame {f}: {v} vs {truth}"
                    );
                }
            }
        }
    }
}

/// Property: three segments concatenate to exactly the single-file recording.
#[test]
fn segments_concatenate_in_name_order() {
    let one = FixtureSpec::default();
    let three = FixtureSpec {
        segments: 3,
        ..FixtureSpec::default()
    };
    let (_, a) = accepted(&mut one.build());
    let (b, c) = accepted(&mut three.build());
    assert_eq!(b.segments.len(), 3);
    assert_eq!(b.segments[0].file, "aba-001.wav");
    assert_eq!(b.segments[1].first_frame, b.segments[0].n_frames);
    assert_eq!(
        b.n_frames,
        b.segments.iter().map(|s| s.n_frames).sum::<u64>()
    );
    for (x, y) in a.iter().zip(&c) {
        assert_eq!(x.len(), y.len());
        assert!(x.iter().zip(y).all(|(u, v)| (u - v).abs() < 1e-7));
    }
}

/// Properties of the digest: folder and tar agree; ignored files do not
/// enter; one changed byte changes it; it equals the documented construction.
#[test]
fn digest_is_canonical() {
    use sha2::{Digest, Sha256};
    let spec = FixtureSpec::default();
    let mem = spec.build();
    let (a, _) = accepted(&mut mem.clone());
    let mut tar = TarSource::new(Cursor::new(tar_of(&mem, "trip-2026-03-14"))).expect("valid tar");
    let (b, _) = accepted(&mut tar);
    assert_eq!(a.digest, b.digest);

    let mut extra = mem.clone();
    extra.insert("README.txt", "hello");
    let (c, _) = accepted(&mut extra);
    assert_eq!(a.digest, c.digest);
    assert!(
        c.warnings
            .iter()
            .any(|w| w.file == "README.txt" && w.kind == WarningKind::IgnoredFile)
    );

    let mut changed = mem.clone();
    changed.insert(
        "defects.csv",
        spec.defects_csv().replace("0.3,22", "0.3,23"),
    );
    assert_ne!(accepted(&mut changed).0.digest, a.digest);

    // Independent recomputation from the spec in lib.rs docs.
    let mut h = Sha256::new();
    for (name, bytes) in &mem.files {
        h.update(name.as_bytes());
        h.update([0u8]);
        h.update(Sha256::digest(bytes));
    }
    assert_eq!(a.digest, hex::encode(h.finalize()));
}

/// A failing sink aborts validation with the sink's error.
#[test]
fn sink_failure_aborts() {
    let r = bundle::validate_bundle(&mut FixtureSpec::default().build(), |_, _| {
        Err(std::io::Error::other("disk full"))
    });
    assert!(matches!(r, Err(BundleError::Sink(e)) if e.to_string() == "disk full"));
}

// ---------------------------------------------------------------- missing files, trip.json

#[test]
fn missing_required_files_are_each_named() {
    let mut m = FixtureSpec::default().build();
    m.files.remove("trip.json");
    m.files.remove("position.csv");
    m.files.remove("aba.wav");
    let e = errors(&mut m);
    for f in ["trip.json", "position.csv", "aba.wav"] {
        let i = only(&e, f);
        assert_eq!((&i.at, &i.reason), (&Location::File, &Reason::MissingFile));
    }
}

#[test]
fn unknown_format_is_rejected() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    m.insert(
        "trip.json",
        spec.trip_json().replace("smw-trip/1", "smw-trip/2"),
    );
    let e = errors(&mut m);
    let i = only(&e, "trip.json");
    assert_eq!(i.at, field("format"));
    assert_eq!(
        i.reason,
        Reason::UnknownFormat {
            found: "smw-trip/2".into()
        }
    );
}

#[test]
fn invalid_json_is_rejected() {
    let mut m = FixtureSpec::default().build();
    m.insert("trip.json", "{\"format\": \"smw-trip/1\",");
    let e = errors(&mut m);
    assert!(matches!(only(&e, "trip.json").reason, Reason::Json { .. }));
}

/// Every bad channel field is reported at once, each with its JSON path.
#[test]
fn every_bad_trip_field_is_listed() {
    let spec = FixtureSpec::default();
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    v["sample_rate_hz"] = serde_json::json!(-5);
    v["orientation"] = serde_json::json!("sideways");
    v["recorded_at"] = serde_json::json!("yesterday");
    v.as_object_mut().expect("obj").remove("vehicle");
    v["channels"][0]["side"] = serde_json::json!("up");
    v["channels"][1]["name"] = serde_json::json!("ab1l_v");
    v["channels"][2]
        .as_object_mut()
        .expect("obj")
        .remove("axis");
    v["channels"][2]["unit"] = serde_json::json!("g");
    v["channels"][3]["scale"] = serde_json::json!(0.0);
    v["channels"][3]["axle"] = serde_json::json!(0);
    v["channels"][3]["offset_m"] = serde_json::json!("far");
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    let e = errors(&mut m);
    let trip: Vec<_> = e.iter().filter(|i| i.file == "trip.json").collect();
    let expect = [
        ("sample_rate_hz", "invalid"),
        ("orientation", "invalid"),
        ("recorded_at", "invalid"),
        ("vehicle", "missing"),
        ("channels[0].side", "invalid"),
        ("channels[1].name", "duplicate"),
        ("channels[2].axis", "missing"),
        ("channels[2].unit", "invalid"),
        ("channels[3].scale", "invalid"),
        ("channels[3].axle", "invalid"),
        ("channels[3].offset_m", "invalid"),
    ];
    for (path, kind) in expect {
        let hit = trip
            .iter()
            .find(|i| i.at == field(path))
            .unwrap_or_else(|| panic!("no issue for {path}: {trip:#?}"));
        let ok = match kind {
            "missing" => hit.reason == Reason::Missing,
            "duplicate" => matches!(hit.reason, Reason::Duplicate { .. }),
            _ => matches!(hit.reason, Reason::Invalid { .. }),
        };
        assert!(ok, "{path}: {:?}", hit.reason);
    }
    assert_eq!(trip.len(), expect.len(), "{trip:#?}");
}

#[test]
fn empty_channel_list_is_rejected() {
    let spec = FixtureSpec::default();
    let mut v: serde_json::Value = serde_json::from_str(&spec.trip_json()).expect("json");
    v["channels"] = serde_json::json!([]);
    let mut m = spec.build();
    m.insert("trip.json", v.to_string());
    let e = errors(&mut m);
    assert_eq!(only(&e, "trip.json").at, field("channels"));
}

// ---------------------------------------------------------------- WAV

#[test]
fn wrong_channel_count_is_rejected() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    let three = FixtureSpec {
        channels: 3,
        ..spec
    };
    m.insert("aba.wav", three.wav_files().remove(0).1);
    let e = errors(&mut m);
    let i = only(&e, "aba.wav");
    assert_eq!(i.at, field("fmt.channels"));
    assert_eq!(
        i.reason,
        Reason::TripMismatch {
            what: "channel count".into(),
            trip: 4,
            wav: 3
        }
    );
}

#[test]
fn wrong_sample_rate_is_rejected() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    m.insert(
        "trip.json",
        spec.trip_json()
            .replace("\"sample_rate_hz\": 2000", "\"sample_rate_hz\": 20000"),
    );
    let e = errors(&mut m);
    let i = only(&e, "aba.wav");
    assert_eq!(
        i.reason,
        Reason::TripMismatch {
            what: "sample rate".into(),
            trip: 20_000,
            wav: 2000
        }
    );
}

#[test]
fn truncated_wav_is_rejected() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    let wav = m.files.get_mut("aba.wav").expect("wav");
    let full = (spec.n_frames() * 4 * 4) as u64;
    wav.truncate(wav.len() - 1001);
    let e = errors(&mut m);
    assert_eq!(
        only(&e, "aba.wav").reason,
        Reason::WavTruncated {
            declared: full,
            actual: full - 1001
        }
    );
}

#[test]
fn nan_and_infinite_samples_are_located() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    let n = spec.n_frames();
    let mut data: Vec<f64> = (0..n)
        .flat_map(|f| (0..4).map(move |c| (c, f)))
        .map(|(c, f)| spec.wav_value(c, f))
        .collect();
    data[1234 * 4 + 2] = f64::NAN;
    data[1500 * 4 + 2] = f64::INFINITY;
    data[77 * 4] = f64::NEG_INFINITY;
    m.insert(
        "aba.wav",
        wav_bytes(SampleFormat::Float32, false, 4, 2000, &data),
    );
    let e = errors(&mut m);
    let wav: Vec<_> = e.iter().filter(|i| i.file == "aba.wav").collect();
    assert_eq!(wav.len(), 2, "{wav:#?}");
    assert_eq!(
        wav[0].at,
        Location::Sample {
            frame: 77,
            channel: 0
        }
    );
    assert_eq!(wav[0].reason, Reason::NonFiniteSample { count: 1 });
    assert_eq!(
        wav[1].at,
        Location::Sample {
            frame: 1234,
            channel: 2
        }
    );
    assert_eq!(wav[1].reason, Reason::NonFiniteSample { count: 2 });
}

#[test]
fn mismatched_segment_formats_are_named() {
    let spec = FixtureSpec {
        segments: 2,
        ..FixtureSpec::default()
    };
    let mut m = spec.build();
    let pcm = FixtureSpec {
        sample_format: SampleFormat::Pcm16,
        ..spec.clone()
    };
    m.insert("aba-002.wav", pcm.wav_files().remove(1).1);
    let e = errors(&mut m);
    let i = only(&e, "aba-002.wav");
    assert_eq!(i.at, field("fmt.sample_format"));
    assert_eq!(
        i.reason,
        Reason::SegmentMismatch {
            what: "sample_format".into(),
            this: "Pcm16".into(),
            first: "Float32".into(),
            first_file: "aba-001.wav".into()
        }
    );
}

#[test]
fn inconsistent_segment_names_are_rejected() {
    // aba.wav next to numbered segments.
    let mut m = FixtureSpec {
        segments: 2,
        ..FixtureSpec::default()
    }
    .build();
    m.insert("aba.wav", FixtureSpec::default().wav_files().remove(0).1);
    let e = errors(&mut m);
    assert!(matches!(
        only(&e, "aba.wav").reason,
        Reason::SegmentNaming { .. }
    ));
    // A gap: 001, 003.
    let mut m = FixtureSpec {
        segments: 3,
        ..FixtureSpec::default()
    }
    .build();
    m.files.remove("aba-002.wav");
    let e = errors(&mut m);
    assert!(matches!(
        only(&e, "aba-003.wav").reason,
        Reason::SegmentNaming { .. }
    ));
    // Not three digits.
    let mut m = FixtureSpec::default().build();
    let w = m.files.remove("aba.wav").expect("wav");
    m.insert("aba-1.wav", w);
    let e = errors(&mut m);
    assert!(matches!(
        only(&e, "aba-1.wav").reason,
        Reason::SegmentNaming { .. }
    ));
}

#[test]
fn malformed_and_unsupported_wavs_are_rejected() {
    let spec = FixtureSpec::default();
    let good = spec.wav_files().remove(0).1;
    let case = |bytes: Vec<u8>| {
        let mut m = spec.build();
        m.insert("aba.wav", bytes);
        only(&errors(&mut m), "aba.wav").clone()
    };
    // Not RIFF.
    let i = case(b"ID3\x03 not a wav file at all".to_vec());
    assert_eq!(i.at, Location::Offset { offset: 0 });
    assert!(matches!(i.reason, Reason::WavMalformed { .. }));
    // Format tag 2 (ADPCM).
    let mut b = good.clone();
    b[20] = 2;
    let i = case(b);
    assert_eq!(i.at, Location::Offset { offset: 12 });
    assert!(matches!(i.reason, Reason::WavUnsupported { .. }));
    // 8-bit PCM.
    let i = case(
        wav_bytes(SampleFormat::Pcm16, false, 4, 2000, &[0.0; 8])
            .into_iter()
            .enumerate()
            .map(|(k, v)| match k {
                20 => 1,
                34 => 8,
                _ => v,
            })
            .collect(),
    );
    assert!(matches!(i.reason, Reason::WavUnsupported { .. }), "{i:?}");
    // Block align inconsistent with channels × bytes.
    let mut b = good.clone();
    b[32] = 7;
    assert!(matches!(case(b).reason, Reason::WavMalformed { .. }));
    // No data chunk: cut right after the fmt and LIST chunks.
    let cut = 12 + 8 + 16 + 12;
    let i = case(good[..cut].to_vec());
    assert!(
        matches!(&i.reason, Reason::WavMalformed { detail } if detail.contains("data chunk")),
        "{i:?}"
    );
}

// ---------------------------------------------------------------- position.csv

fn with_positions(csv: &str) -> MemorySource {
    let mut m = FixtureSpec::default().build();
    m.insert("position.csv", csv.to_owned());
    m
}

fn csv_rows(rows: &[(f64, &str, f64, f64)]) -> String {
    let mut s = "t_s,line,km,speed_kmh\n".to_owned();
    for (t, l, km, v) in rows {
        s.push_str(&format!("{t},{l},{km},{v}\n"));
    }
    s
}

/// Rows at 10 Hz over the 3 s recording, km consistent with 80 km/h.
fn good_rows() -> Vec<(f64, &'static str, f64, f64)> {
    (0..=30)
        .map(|i| {
            (
                f64::from(i) / 10.0,
                "5510",
                12.345 + 80.0 / 3600.0 * f64::from(i) / 10.0,
                80.0,
            )
        })
        .collect()
}

#[test]
fn position_columns_in_any_order_with_optional_ones() {
    let mut s = "speed_kmh,lon,km,t_s,lat,line\n".to_owned();
    for (t, l, km, v) in good_rows() {
        s.push_str(&format!("{v},11.5,{km},{t},48.1,{l}\n"));
    }
    let (b, _) = accepted(&mut with_positions(&s));
    assert_eq!(b.fixes.len(), 31);
    assert_eq!(b.fixes[3].lat_deg, Some(48.1));
    assert_eq!(b.fixes[3].track, None);
}

#[test]
fn non_increasing_t_s_is_rejected_at_its_row() {
    let mut r = good_rows();
    r[5].0 = r[4].0; // line 7 (header is line 1, row k is line k + 2)
    let e = errors(&mut with_positions(&csv_rows(&r)));
    let i = only(&e, "position.csv");
    assert_eq!(i.at, row(7, Some("t_s")));
    assert!(matches!(i.reason, Reason::NotIncreasing { .. }));
}

#[test]
fn negative_speed_is_rejected_at_its_row() {
    let mut r = good_rows();
    r[10].3 = -1.0;
    let e = errors(&mut with_positions(&csv_rows(&r)));
    let i = only(&e, "position.csv");
    assert_eq!(i.at, row(12, Some("speed_kmh")));
    assert_eq!(i.reason, Reason::NegativeSpeed { speed_kmh: -1.0 });
}

#[test]
fn position_log_must_cover_the_recording() {
    // Starts at 1.5 s (> 1 s after the first sample).
    let r: Vec<_> = good_rows().into_iter().filter(|x| x.0 >= 1.5).collect();
    let e = errors(&mut with_positions(&csv_rows(&r)));
    let i = only(&e, "position.csv");
    assert!(matches!(&i.reason, Reason::NotCovering { detail } if detail.starts_with("first fix")));
    // Ends at 1.9 s, recording ends at 3 s.
    let r: Vec<_> = good_rows().into_iter().filter(|x| x.0 < 1.95).collect();
    let e = errors(&mut with_positions(&csv_rows(&r)));
    assert!(
        matches!(&only(&e, "position.csv").reason, Reason::NotCovering { detail } if detail.starts_with("last fix"))
    );
    // Exactly at the tolerance: first fix at 1.0 s, last at 2.0 s: accepted.
    let r: Vec<_> = good_rows()
        .into_iter()
        .filter(|x| x.0 >= 0.95 && x.0 < 2.05)
        .collect();
    accepted(&mut with_positions(&csv_rows(&r)));
}

#[test]
fn malformed_position_rows_are_each_listed() {
    let mut s = csv_rows(&good_rows());
    let mut lines: Vec<String> = s.lines().map(str::to_owned).collect();
    lines[3] = "0.2,5510,12.35".to_owned(); // too few fields (line 4)
    lines[6] = "0.5,5510,twelve,80".to_owned(); // bad km (line 7)
    lines[8] = "0.7,,12.3500,80".to_owned(); // empty line (line 9)
    lines[10] = "0.9,5510,12.35,NaN".to_owned(); // non-finite speed (line 11)
    s = lines.join("\n") + "\n";
    let e = errors(&mut with_positions(&s));
    let p: Vec<_> = e.iter().filter(|i| i.file == "position.csv").collect();
    assert_eq!(p.len(), 4, "{p:#?}");
    assert_eq!(p[0].at, row(4, None));
    assert!(matches!(p[0].reason, Reason::MalformedRow { .. }));
    assert_eq!(p[1].at, row(7, Some("km")));
    assert!(matches!(p[1].reason, Reason::Invalid { .. }));
    assert_eq!(
        (&p[2].at, &p[2].reason),
        (&row(9, Some("line")), &Reason::Missing)
    );
    assert_eq!(p[3].at, row(11, Some("speed_kmh")));
}

#[test]
fn missing_position_column_and_empty_log_are_rejected() {
    let e = errors(&mut with_positions("t_s,line,speed_kmh\n0,5510,80\n"));
    let i = only(&e, "position.csv");
    assert_eq!(
        (&i.at, &i.reason),
        (
            &Location::Column {
                column: "km".into()
            },
            &Reason::Missing
        )
    );
    let e = errors(&mut with_positions("t_s,line,km,speed_kmh\n"));
    assert_eq!(only(&e, "position.csv").reason, Reason::Empty);
}

/// Warnings (accepted bundle): slow stretch and suspect odometer, with the
/// spec's thresholds; no odometer warning for a short mismatch or across a
/// chainage break or line change.
#[test]
fn position_warnings_follow_the_spec_thresholds() {
    let duration = 40.0;
    let spec = FixtureSpec {
        duration_s: duration,
        sample_rate_hz: 200,
        ..FixtureSpec::default()
    };
    // km advances `factor` × faster than speed_kmh says during [a, b) s.
    let log = |factor: f64, a: f64, b: f64, jump_at: Option<(f64, f64, &str)>| {
        let mut s = "t_s,line,km,speed_kmh\n".to_owned();
        let (mut km, v) = (10.0, 80.0);
        for i in 0..=400 {
            let t = f64::from(i) / 10.0;
            let mut line = "5510";
            if let Some((tj, dkm, l)) = jump_at.filter(|j| t >= j.0) {
                line = l;
                if (t - tj).abs() < 1e-9 {
                    km += dkm;
                }
            }
            let speed = if t > 35.0 { 5.0 } else { v };
            s.push_str(&format!("{t:.1},{line},{km:.6},{speed}\n"));
            let f = if t >= a && t < b { factor } else { 1.0 };
            km += f * speed / 3600.0 * 0.1;
        }
        s
    };
    let run = |csv: String| {
        let mut m = spec.build();
        m.insert("position.csv", csv);
        accepted(&mut m).0.warnings
    };
    // 15 s at +30%: one odometer warning; the 5 km/h tail: one slow stretch.
    let w = run(log(1.3, 5.0, 20.0, None));
    let odo: Vec<_> = w
        .iter()
        .filter(|x| matches!(x.kind, WarningKind::SuspectOdometer { .. }))
        .collect();
    assert_eq!(odo.len(), 1, "{w:#?}");
    let Location::Time { start_s, end_s } = odo[0].at else {
        panic!("time")
    };
    assert!(
        start_s > 2.0 && start_s < 5.5 && end_s > 19.5 && end_s < 22.5,
        "{start_s}..{end_s}"
    );
    let WarningKind::SuspectOdometer {
        max_relative_difference,
    } = odo[0].kind
    else {
        unreachable!()
    };
    assert!((max_relative_difference - 0.3).abs() < 0.02);
    let slow: Vec<_> = w
        .iter()
        .filter(|x| x.kind == WarningKind::SlowStretch)
        .collect();
    assert_eq!(slow.len(), 1);
    assert_eq!(
        slow[0].at,
        Location::Time {
            start_s: 35.1,
            end_s: 40.0
        }
    );
    // 5 s at +30%: too short. 15 s at +15%: within 20%.
    for csv in [log(1.3, 5.0, 10.0, None), log(1.15, 5.0, 20.0, None)] {
        assert!(
            !run(csv)
                .iter()
                .any(|x| matches!(x.kind, WarningKind::SuspectOdometer { .. }))
        );
    }
    // A chainage break (+0.5 km) or a line change does not count as odometer error.
    for jump in [(12.0, 0.5, "5510"), (12.0, -3.0, "5511")] {
        assert!(
            !run(log(1.0, 0.0, 0.0, Some(jump)))
                .iter()
                .any(|x| matches!(x.kind, WarningKind::SuspectOdometer { .. }))
        );
    }
}

// ---------------------------------------------------------------- defects.csv

#[test]
fn bad_defect_rows_are_each_listed() {
    let mut m = FixtureSpec::default().build();
    m.insert(
        "defects.csv",
        "id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n\
         A,5510,12.3600,middle,squat,severe,1.1,48,40\n\
         B,5510,12.3700,left,crack,,,,\n\
         C,5510,12.3800,left,squat,,,,\n\
         D,5510,12.3900,left,weld,light,,,\n\
         E,5510,12.4000,left,squat,light,-0.2,,\n\
         A,5510,12.4100,left,other,,,,\n",
    );
    let e = errors(&mut m);
    let d: Vec<_> = e
        .iter()
        .filter(|i| i.file == "defects.csv")
        .map(|i| (i.at.clone(), i.reason.clone()))
        .collect();
    let cols: Vec<(u64, &str)> = d
        .iter()
        .map(|(at, _)| match at {
            Location::Row {
                line,
                column: Some(c),
            } => (*line, c.as_str()),
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(
        cols,
        [
            (2, "rail"),
            (3, "kind"),
            (4, "severity"),
            (5, "severity"),
            (6, "depth_mm"),
            (7, "id")
        ]
    );
    assert_eq!(d[2].1, Reason::Missing);
    assert!(matches!(d[5].1, Reason::Duplicate { .. }));
}

#[test]
fn defects_without_optional_columns_are_accepted() {
    let mut m = FixtureSpec::default().build();
    m.insert(
        "defects.csv",
        "kind,id,km,line,rail\nweld,W1,12.5,5510,left\n",
    );
    let d = accepted(&mut m).0.defects.expect("defects");
    assert_eq!(
        (d[0].kind, d[0].severity, d[0].length_m),
        (DefectKind::Weld, None, None)
    );
}

// ---------------------------------------------------------------- tar

fn tar_errors(entries: Vec<TarEntry>) -> Vec<bundle::Issue> {
    match TarSource::new(Cursor::new(ustar(&entries))) {
        Err(BundleError::Invalid(e)) => e.errors,
        Err(e) => panic!("tar not read: {e}"),
        Ok(_) => panic!("tar accepted"),
    }
}

fn good_entries() -> Vec<TarEntry> {
    FixtureSpec::default()
        .build()
        .files
        .into_iter()
        .map(|(n, d)| TarEntry::file(&format!("b/{n}"), d))
        .collect()
}

#[test]
fn unsafe_tar_entries_are_rejected() {
    let cases: Vec<(TarEntry, &str)> = vec![
        (TarEntry::file("/etc/passwd", "x"), "absolute"),
        (TarEntry::file("b/../../x", "x"), ".."),
        (
            TarEntry {
                path: "b/link".into(),
                kind: b'2',
                data: vec![],
            },
            "links",
        ),
        (
            TarEntry {
                path: "b/hard".into(),
                kind: b'1',
                data: vec![],
            },
            "links",
        ),
        (
            TarEntry {
                path: "b/fifo".into(),
                kind: b'6',
                data: vec![],
            },
            "only regular",
        ),
        (
            TarEntry::file("other/trip.json", "x"),
            "outside the bundle folder",
        ),
        (
            TarEntry::file("loose.txt", "x"),
            "outside the bundle folder",
        ),
    ];
    for (bad, why) in cases {
        let mut entries = good_entries();
        entries.push(bad.clone());
        let e = tar_errors(entries);
        assert_eq!(e.len(), 1, "{why}: {e:#?}");
        assert_eq!(e[0].file, "bundle.tar");
        assert!(
            matches!(&e[0].reason, Reason::TarEntry { path, detail } if *path == bad.path && detail.contains(why)),
            "{why}: {:?}",
            e[0].reason
        );
    }
    let mut entries = good_entries();
    entries.push(TarEntry::file("b/./trip.json", "{}"));
    let e = tar_errors(entries);
    assert!(matches!(&e[0].reason, Reason::Duplicate { name, .. } if name == "b/./trip.json"));
}

#[test]
fn valid_tar_validates_like_the_folder() {
    let mem = FixtureSpec {
        segments: 2,
        ..FixtureSpec::default()
    }
    .build();
    let (a, x) = accepted(&mut mem.clone());
    let r =
        bundle::validate_tar(Cursor::new(tar_of(&mem, "bundle")), |_, _| Ok(())).expect("valid");
    assert_eq!(r.digest, a.digest);
    assert_eq!(r.n_frames, a.n_frames);
    let mut tar = TarSource::new(Cursor::new(tar_of(&mem, "bundle"))).expect("tar");
    assert_eq!(tar.folder(), "bundle");
    let (_, y) = accepted(&mut tar);
    assert_eq!(x, y);
}

// ---------------------------------------------------------------- all at once

/// Errors in several files are reported together.
#[test]
fn errors_across_files_are_collected() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    m.insert(
        "trip.json",
        spec.trip_json().replace("\"forward\"", "\"ahead\""),
    );
    let mut r = good_rows();
    r[3].3 = -3.0;
    m.insert("position.csv", csv_rows(&r));
    m.files.get_mut("aba.wav").expect("wav").truncate(500);
    m.insert(
        "defects.csv",
        "id,line,km,rail,kind\nX,5510,abc,left,weld\n",
    );
    let e = errors(&mut m);
    for f in ["trip.json", "aba.wav", "position.csv", "defects.csv"] {
        only(&e, f);
    }
    let json = serde_json::to_value(bundle::BundleErrors { errors: e }).expect("serialise");
    assert_eq!(json["errors"][0]["file"], "trip.json");
    assert_eq!(json["errors"][0]["at"]["kind"], "field");
}

/// Structure: unknown chunks of odd size are skipped with their pad byte, and
/// chunks after the data chunk are ignored (truth: the same samples as the
/// plain file).
#[test]
fn odd_unknown_chunks_and_trailing_chunks_are_skipped() {
    let spec = FixtureSpec::default();
    let plain = spec.wav_files().remove(0).1;
    // Insert "junk" chunk of 3 bytes (+1 pad) right after "WAVE", append a trailing chunk.
    let mut b = plain[..12].to_vec();
    b.extend_from_slice(b"junk");
    b.extend_from_slice(&3u32.to_le_bytes());
    b.extend_from_slice(&[1, 2, 3, 0]);
    b.extend_from_slice(&plain[12..]);
    b.extend_from_slice(b"id3 ");
    b.extend_from_slice(&2u32.to_le_bytes());
    b.extend_from_slice(&[9, 9]);
    let (_, reference) = accepted(&mut spec.build());
    let mut m = spec.build();
    m.insert("aba.wav", b);
    let (v, out) = accepted(&mut m);
    assert_eq!(v.n_frames as usize, spec.n_frames());
    assert_eq!(out, reference);
}

/// Contract: once a WAV error is seen the sink gets nothing more (here: a NaN
/// in the first block, so nothing at all).
#[test]
fn sink_is_not_fed_after_an_error() {
    let spec = FixtureSpec::default();
    let n = spec.n_frames();
    let mut data: Vec<f64> = (0..n * 4).map(|k| spec.wav_value(k % 4, k / 4)).collect();
    data[10 * 4 + 1] = f64::NAN;
    let mut m = spec.build();
    m.insert(
        "aba.wav",
        wav_bytes(SampleFormat::Float32, false, 4, 2000, &data),
    );
    let (r, out) = support::run(&mut m);
    assert!(matches!(r, Err(BundleError::Invalid(_))));
    assert!(
        out.iter().all(Vec::is_empty),
        "sink received {} samples",
        out.iter().map(Vec::len).sum::<usize>()
    );
}

/// Spreadsheet exports: a UTF-8 BOM before the header and `20000.0` for an
/// integer are accepted; the digest still covers the bytes as sent.
#[test]
fn bom_and_integral_floats_are_accepted() {
    let spec = FixtureSpec::default();
    let mut m = spec.build();
    let mut csv = b"\xEF\xBB\xBF".to_vec();
    csv.extend_from_slice(spec.position_csv().as_bytes());
    m.insert("position.csv", csv);
    m.insert(
        "trip.json",
        spec.trip_json()
            .replace("\"sample_rate_hz\": 2000", "\"sample_rate_hz\": 2000.0"),
    );
    let (b, _) = accepted(&mut m);
    assert_eq!(b.trip.sample_rate_hz, 2000);
    assert_ne!(b.digest, accepted(&mut spec.build()).0.digest);
    let mut m = spec.build();
    m.insert(
        "trip.json",
        spec.trip_json()
            .replace("\"sample_rate_hz\": 2000", "\"sample_rate_hz\": 2000.5"),
    );
    assert_eq!(
        only(&errors(&mut m), "trip.json").at,
        field("sample_rate_hz")
    );
}

/// Truth: the generator's header fields; frames from the declared data size.
#[test]
fn wav_header_alone_gives_format_and_frames() {
    let spec = FixtureSpec {
        sample_format: SampleFormat::Pcm24,
        extensible: true,
        channels: 6,
        ..FixtureSpec::default()
    };
    let bytes = spec.wav_files().remove(0).1;
    let (f, frames) = bundle::read_wav_format("aba.wav", bytes.as_slice()).expect("valid header");
    assert_eq!(
        (f.channels, f.sample_rate_hz, f.sample_format),
        (6, 2000, SampleFormat::Pcm24)
    );
    assert_eq!(frames as usize, spec.n_frames());
}
