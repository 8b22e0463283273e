//! Bundle verdicts through the HTTP upload path.

use bundle::fixture::{FixtureSpec, TarEntry, tar_of, ustar, wav_bytes};
use bundle::{MemorySource, SampleFormat};

use crate::support::App;

fn valid() -> (FixtureSpec, MemorySource) {
    let spec = FixtureSpec::default();
    let src = spec.build();
    (spec, src)
}

#[tokio::test]
async fn accepted_bundle_is_converted_and_a_second_upload_is_a_duplicate() {
    let app = App::new().await;
    let (spec, src) = valid();
    let b = app.submit(&src).await;
    let v = app.verdict(b).await;
    assert_eq!(v["state"], "accepted", "{v}");
    let trip_id = v["trip_id"].as_i64().expect("trip id");

    // Truth: the fixture's closed-form samples, × scale (1 for float WAVs).
    let blobs = blob::BlobStore::open(&blob::BlobConfig::Local {
        root: app.dir.path().to_path_buf(),
        direct_io: true,
    })
    .expect("blobs");
    let trip = db::trips::get_trip(&app.db.pool, trip_id)
        .await
        .expect("db")
        .expect("trip");
    assert_eq!(trip.n_frames as usize, spec.n_frames());
    let channels = crate::support::stored_samples_are(&blobs, &trip.blob_prefix, &spec).await;
    for (ch, x) in channels.iter().enumerate() {
        // Envelope level 1 against a direct min/max over each block of 16 samples.
        let env = blobs
            .get(&format!("{}/ch{ch}.env1", trip.blob_prefix))
            .await
            .expect("envelope blob");
        let entries = bundle::store::read_envelope(&env, 0, (x.len() as u64).div_ceil(16))
            .expect("decode envelope");
        for (j, e) in entries.iter().enumerate() {
            let block = &x[16 * j..(16 * j + 16).min(x.len())];
            let mn = block.iter().copied().fold(f32::INFINITY, f32::min);
            let mx = block.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert!(
                (e.min - mn).abs() < 1e-7 && (e.max - mx).abs() < 1e-7,
                "entry {j}"
            );
        }
    }
    // defects.csv registered as ground truth: 3 rows in the fixture.
    let defects = db::trips::trip_defects(&app.db.pool, trip_id)
        .await
        .expect("db");
    assert_eq!(defects.len(), 3);
    assert!(
        defects
            .iter()
            .any(|d| d.defect_id == "A" && d.kind == "squat")
    );

    // The same content again, this time as a tar: the digest matches, no new trip.
    let b2 = app.submit_tar(&tar_of(&src, "run-42")).await;
    let v2 = app.verdict(b2).await;
    assert_eq!(v2["state"], "duplicate", "{v2}");
    assert_eq!(v2["trip_id"].as_i64(), Some(trip_id));
    assert_eq!(v2["digest"], v["digest"]);
    assert_eq!(db::trips::count_trips(&app.db.pool).await.expect("db"), 1);
    // The duplicate's conversion was removed: only the first trip's prefix remains.
    let other = format!("recordings/{b2}/");
    assert!(
        !app.blob_files().iter().any(|f| f.contains(&other)),
        "duplicate left blobs"
    );
    app.stop().await;
}

/// The same files uploaded again are answered at bundle creation, from the uploads'
/// SHA-256s, as a duplicate of the trip: no ingest job runs for them.
#[tokio::test]
async fn identical_files_are_a_duplicate_when_the_bundle_is_created() {
    use sha2::{Digest, Sha256};

    let app = App::new().await;
    let (_, src) = valid();
    let b = app.submit(&src).await;
    let v = app.verdict(b).await;
    assert_eq!(v["state"], "accepted", "{v}");
    let trip_id = v["trip_id"].as_i64().expect("trip id");

    // Truth: the digest of the bundle crate's docs, computed here from the file bytes.
    let mut files: Vec<(&String, &Vec<u8>)> = src.files.iter().collect();
    files.sort();
    let mut d = Sha256::new();
    for (name, data) in files {
        d.update(name.as_bytes());
        d.update([0u8]);
        d.update(Sha256::digest(data));
    }
    let digest = hex::encode(d.finalize());
    assert_eq!(v["digest"], digest.as_str());

    let mut ids = Vec::new();
    for (name, data) in &src.files {
        ids.push(app.upload(name, data).await);
    }
    let v2 = app.create_bundle_view(&ids).await;
    assert_eq!(v2["state"], "duplicate", "{v2}");
    assert_eq!(v2["trip_id"].as_i64(), Some(trip_id));
    assert_eq!(v2["digest"], digest.as_str());
    assert!(v2["job_id"].is_null(), "{v2}");
    let b2 = v2["id"].as_i64().expect("bundle id");
    // The verdict stands and the uploads are cleaned up.
    let after = app.verdict(b2).await;
    assert_eq!(after["state"], "duplicate");
    let (ingests,): (i64,) = sqlx::query_as("SELECT count(*) FROM job WHERE kind = 'ingest'")
        .fetch_one(&app.db.pool)
        .await
        .expect("db");
    assert_eq!(ingests, 1, "only the first bundle was ingested");
    assert_eq!(db::trips::count_trips(&app.db.pool).await.expect("db"), 1);
    let other = format!("recordings/{b2}/");
    assert!(!app.blob_files().iter().any(|f| f.contains(&other)));
    app.stop().await;
}

/// One corrupted bundle per validation rule and the error code it must produce.
fn corruptions() -> Vec<(&'static str, &'static str, &'static str, Source)> {
    let (spec, good) = valid();
    let with = |name: &str, data: Vec<u8>| {
        let mut s = good.clone();
        s.insert(name, data);
        Source::Files(s)
    };
    let without = |name: &str| {
        let mut s = good.clone();
        s.files.remove(name);
        Source::Files(s)
    };
    let wav = good.files["aba.wav"].clone();
    let pos = spec.position_csv();
    let mut v = vec![
        (
            "missing trip.json",
            "trip.json",
            "missing_file",
            without("trip.json"),
        ),
        (
            "missing position.csv",
            "position.csv",
            "missing_file",
            without("position.csv"),
        ),
        (
            "unknown format",
            "trip.json",
            "unknown_format",
            with(
                "trip.json",
                spec.trip_json()
                    .replace("smw-trip/1", "smw-trip/9")
                    .into_bytes(),
            ),
        ),
        (
            "missing field",
            "trip.json",
            "missing",
            with("trip.json", {
                let mut t: serde_json::Value =
                    serde_json::from_str(&spec.trip_json()).expect("fixture json");
                t.as_object_mut().expect("object").remove("vehicle");
                t.to_string().into_bytes()
            }),
        ),
        (
            "channel count differs",
            "aba.wav",
            "trip_mismatch",
            with(
                "trip.json",
                FixtureSpec {
                    channels: 3,
                    ..spec.clone()
                }
                .trip_json()
                .into_bytes(),
            ),
        ),
        (
            "sample rate differs",
            "aba.wav",
            "trip_mismatch",
            with(
                "trip.json",
                FixtureSpec {
                    sample_rate_hz: 1000,
                    ..spec.clone()
                }
                .trip_json()
                .into_bytes(),
            ),
        ),
        (
            "truncated WAV",
            "aba.wav",
            "wav_truncated",
            with("aba.wav", wav[..wav.len() - 1000].to_vec()),
        ),
        (
            "malformed WAV",
            "aba.wav",
            "wav_malformed",
            with("aba.wav", b"RIFX not a wave file at all".to_vec()),
        ),
        ("malformed row", "position.csv", "malformed_row", {
            let mut p = pos.clone();
            p.push_str("31.000,5510\n");
            with("position.csv", p.into_bytes())
        }),
        ("non-increasing t_s", "position.csv", "not_increasing", {
            let lines: Vec<&str> = pos.lines().collect();
            let mut p = lines[..3].join("\n");
            p.push('\n');
            p.push_str(lines[2]);
            p.push('\n');
            p.push_str(&lines[3..].join("\n"));
            p.push('\n');
            with("position.csv", p.into_bytes())
        }),
        ("negative speed", "position.csv", "negative_speed", {
            let lines: Vec<String> = pos
                .lines()
                .enumerate()
                .map(|(i, l)| {
                    if i == 5 {
                        l.replace(",80.0,", ",-3.0,")
                    } else {
                        l.to_owned()
                    }
                })
                .collect();
            with("position.csv", (lines.join("\n") + "\n").into_bytes())
        }),
        ("position does not cover", "position.csv", "not_covering", {
            let lines: Vec<&str> = pos.lines().take(12).collect();
            with("position.csv", (lines.join("\n") + "\n").into_bytes())
        }),
    ];
    // A NaN in the last frame of channel 2.
    let n = spec.n_frames();
    let mut data: Vec<f64> = (0..n)
        .flat_map(|f| (0..spec.channels).map(move |c| (c, f)))
        .map(|(c, f)| spec.wav_value(c, f))
        .collect();
    let last = data.len() - spec.channels + 2;
    data[last] = f64::NAN;
    v.push((
        "NaN sample",
        "aba.wav",
        "non_finite_sample",
        with(
            "aba.wav",
            wav_bytes(
                SampleFormat::Float32,
                false,
                spec.channels as u16,
                spec.sample_rate_hz,
                &data,
            ),
        ),
    ));
    // An unsafe tar entry.
    let mut entries: Vec<TarEntry> = good
        .files
        .iter()
        .map(|(n, d)| TarEntry::file(&format!("run/{n}"), d.clone()))
        .collect();
    entries.push(TarEntry::file("run/../../etc/evil", b"x".to_vec()));
    v.push((
        "tar with ..",
        "bundle.tar",
        "tar_entry",
        Source::Tar(ustar(&entries)),
    ));
    v
}

#[derive(Clone)]
enum Source {
    Files(MemorySource),
    Tar(Vec<u8>),
}

#[tokio::test]
async fn every_validation_rule_gives_its_error_and_leaves_only_the_rejection() {
    let app = App::new().await;
    for (what, file, code, src) in corruptions() {
        let b = match &src {
            Source::Files(s) => app.submit(s).await,
            Source::Tar(t) => app.submit_tar(t).await,
        };
        let v = app.verdict(b).await;
        assert_eq!(v["state"], "rejected", "{what}: {v}");
        let issues = v["issues"].as_array().expect("issues");
        assert!(
            issues
                .iter()
                .any(|i| i["file"] == file && i["reason"]["code"] == code),
            "{what}: expected {code} in {file}, got {v}"
        );
        // problem+json view: one item per issue, each naming its file.
        let problem = &v["problem"];
        assert_eq!(problem["status"], 422, "{what}");
        assert_eq!(
            problem["errors"].as_array().map(Vec::len),
            Some(issues.len()),
            "{what}"
        );
        assert!(
            problem["errors"]
                .as_array()
                .expect("errors")
                .iter()
                .any(|e| e["location"].as_str().is_some_and(|l| l.starts_with(file))),
            "{what}: {problem}"
        );
        // Nothing stored: no blobs at all, no trips, no uploads; the record remains.
        assert_eq!(app.blob_files(), Vec::<String>::new(), "{what}: blobs left");
        assert_eq!(db::trips::count_trips(&app.db.pool).await.expect("db"), 0);
        assert_eq!(
            db::uploads::count_uploads(&app.db.pool).await.expect("db"),
            0
        );
        let rec = db::bundles::get(&app.db.pool, b)
            .await
            .expect("db")
            .expect("rejection record");
        assert_eq!(rec.state, db::bundles::BundleState::Rejected);
    }
    app.stop().await;
}

#[tokio::test]
async fn bundle_creation_lists_every_bad_upload() {
    use axum::body::Body;
    use axum::http::{Request, StatusCode};
    let app = App::new().await;
    let incomplete = app.create_upload("trip.json", 10, None).await;
    let incomplete = incomplete.rsplit('/').next().expect("id").to_owned();
    let (status, v) = app
        .json(
            Request::post("/api/v1/bundles")
                .header("content-type", "application/json")
                .body(Body::from(
                    serde_json::json!({"uploads": ["nope", incomplete, uuid::Uuid::new_v4().to_string()]})
                        .to_string(),
                ))
                .expect("request"),
        )
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let locs = crate::support::error_locations(&v);
    assert_eq!(locs, ["uploads[0]", "uploads[1]", "uploads[2]"], "{v}");
    app.stop().await;
}
