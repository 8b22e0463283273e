//! tus 1.0 behaviour: capabilities, interrupted and resumed uploads, checksums,
//! termination.

use axum::body::Body;
use axum::http::{Request, StatusCode};
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use bundle::fixture::{FixtureSpec, tar_of};
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};

use crate::support::App;

/// A body that delivers `data` in 64 kB pieces and then breaks, as a dropped
/// connection does.
fn broken_body(data: Vec<u8>) -> Body {
    let mut items: Vec<Result<bytes::Bytes, std::io::Error>> = data
        .chunks(64 * 1024)
        .map(|c| Ok(bytes::Bytes::copy_from_slice(c)))
        .collect();
    items.push(Err(std::io::Error::new(
        std::io::ErrorKind::ConnectionReset,
        "link dropped",
    )));
    Body::from_stream(futures_util::stream::iter(items))
}

#[tokio::test]
async fn options_advertise_the_extensions() {
    let app = App::new().await;
    let r = app
        .call(
            Request::options("/api/v1/uploads")
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    let h = r.headers();
    assert_eq!(h["tus-version"], "1.0.0");
    let ext = h["tus-extension"].to_str().expect("ascii");
    for e in ["creation", "checksum", "termination", "expiration"] {
        assert!(ext.split(',').any(|x| x == e), "{e} in {ext}");
    }
    assert!(
        h["tus-checksum-algorithm"]
            .to_str()
            .expect("ascii")
            .contains("sha256")
    );
    app.stop().await;
}

#[tokio::test]
async fn upload_interrupted_at_ten_random_offsets_resumes_to_the_same_bytes_and_one_trip() {
    let app = App::new().await;
    let src = FixtureSpec {
        duration_s: 6.0,
        ..Default::default()
    }
    .build();
    let tar = tar_of(&src, "run-7");
    let sha = Sha256::digest(&tar);
    let path = app.create_upload("run-7.tar", tar.len(), Some(&sha)).await;
    // Seeded: ten cut points, each somewhere after the current offset.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20261213);
    let mut cuts: Vec<usize> = (0..10).map(|_| rng.random_range(1..tar.len())).collect();
    cuts.sort_unstable();
    cuts.dedup();
    for &cut in &cuts {
        let offset = app.head_offset(&path).await;
        if cut <= offset {
            continue;
        }
        let r = app
            .patch(&path, offset, broken_body(tar[offset..cut].to_vec()))
            .await;
        // The server answers the broken request however it can; what counts is HEAD.
        let _ = r.status();
        let now = app.head_offset(&path).await;
        // Property (tus core): the bytes that arrived are kept, nothing more.
        assert_eq!(now, cut, "after a break at {cut}");
    }
    let offset = app.head_offset(&path).await;
    let r = app
        .patch(&path, offset, Body::from(tar[offset..].to_vec()))
        .await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    assert_eq!(r.headers()["upload-offset"], tar.len().to_string().as_str());
    let id = path.rsplit('/').next().expect("id").to_owned();

    // Truth: the reassembled parts hash to the original's SHA-256.
    let parts = db::uploads::upload_parts(&app.db.pool, uuid::Uuid::parse_str(&id).expect("uuid"))
        .await
        .expect("db");
    let blobs = blob::BlobStore::open(&blob::BlobConfig::Local {
        root: app.dir.path().to_path_buf(),
        direct_io: true,
    })
    .expect("blobs");
    let mut h = Sha256::new();
    for p in &parts {
        h.update(blobs.get(&p.blob_key).await.expect("part"));
    }
    assert_eq!(h.finalize(), sha);
    assert!(parts.len() > cuts.len() / 2, "each break left its own part");

    let b = app.create_bundle(&[id]).await;
    let v = app.verdict(b).await;
    assert_eq!(v["state"], "accepted", "{v}");
    assert_eq!(db::trips::count_trips(&app.db.pool).await.expect("db"), 1);
    app.stop().await;
}

#[tokio::test]
async fn chunk_and_file_checksums_are_enforced() {
    let app = App::new().await;
    let data: Vec<u8> = (0..100_000u32).map(|i| (i % 251) as u8).collect();
    // Chunk checksum mismatch: 460, nothing appended.
    let path = app.create_upload("aba.wav", data.len(), None).await;
    let wrong = B64.encode(Sha256::digest(b"something else"));
    let r = app
        .call(
            Request::patch(&path)
                .header("tus-resumable", "1.0.0")
                .header("upload-offset", "0")
                .header("content-type", "application/offset+octet-stream")
                .header("upload-checksum", format!("sha256 {wrong}"))
                .body(Body::from(data[..5000].to_vec()))
                .expect("request"),
        )
        .await;
    assert_eq!(r.status().as_u16(), 460);
    assert_eq!(app.head_offset(&path).await, 0);
    // Correct chunk checksum: accepted.
    let right = B64.encode(Sha256::digest(&data[..5000]));
    let r = app
        .call(
            Request::patch(&path)
                .header("tus-resumable", "1.0.0")
                .header("upload-offset", "0")
                .header("content-type", "application/offset+octet-stream")
                .header("upload-checksum", format!("sha256 {right}"))
                .body(Body::from(data[..5000].to_vec()))
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    assert_eq!(app.head_offset(&path).await, 5000);
    // Wrong offset: 409.
    let r = app.patch(&path, 10, Body::from(vec![0u8; 10])).await;
    assert_eq!(r.status(), StatusCode::CONFLICT);

    // Whole-file checksum mismatch: 460 at the last byte, upload reset to 0.
    let bogus = Sha256::digest(b"not this file");
    let path2 = app.create_upload("aba.wav", data.len(), Some(&bogus)).await;
    let r = app.patch(&path2, 0, Body::from(data.clone())).await;
    assert_eq!(r.status().as_u16(), 460);
    assert_eq!(app.head_offset(&path2).await, 0);

    // Termination removes the upload and its parts.
    let r = app
        .call(
            Request::delete(&path)
                .header("tus-resumable", "1.0.0")
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    let r = app
        .call(
            Request::head(&path)
                .header("tus-resumable", "1.0.0")
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
    // Missing Tus-Resumable: 422 naming it; another version: 412 (tus 1.0), each
    // with problem+json.
    let r = app
        .call(Request::head(&path2).body(Body::empty()).expect("request"))
        .await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = app
        .call(
            Request::head(&path2)
                .header("tus-resumable", "0.2.2")
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(r.status(), StatusCode::PRECONDITION_FAILED);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    assert_eq!(r.headers()["tus-version"], "1.0.0");
    app.stop().await;
}

#[tokio::test]
async fn creation_lists_every_bad_parameter() {
    let app = App::new().await;
    let (status, v) = app
        .json(
            Request::post("/api/v1/uploads")
                .header("tus-resumable", "1.0.0")
                .header("upload-length", "-5")
                .header(
                    "upload-metadata",
                    format!("role {},sha256 {}", B64.encode("video"), B64.encode("xyz")),
                )
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let locs = crate::support::error_locations(&v);
    for l in [
        "header.Upload-Length",
        "metadata.filename",
        "metadata.role",
        "metadata.sha256",
    ] {
        assert!(locs.contains(&l), "{l} in {locs:?}");
    }
    app.stop().await;
}

/// Without a declared digest, the server records its own SHA-256 of the stored bytes
/// when the upload completes (also when the running hash was lost and the parts are
/// re-read), and bundle creation compares a client's digest, sent afterwards, with it:
/// a wrong one is named and nothing is created; the right one is accepted.
#[tokio::test]
async fn the_server_records_each_files_digest_and_checks_the_clients_at_bundle_creation() {
    let app = App::new().await;
    let src = FixtureSpec::default().build();
    let mut ids = Vec::new();
    let mut truth = serde_json::Map::new();
    for (i, (name, data)) in src.files.iter().enumerate() {
        let path = app.create_upload(name, data.len(), None).await;
        let id = path.rsplit('/').next().expect("id").to_owned();
        // Two PATCHes. For every other file a refused chunk (wrong Upload-Checksum)
        // comes between them, which drops the running hash as a server restart
        // would: that file's digest is re-read from the stored parts.
        let half = data.len() / 2;
        let r = app.patch(&path, 0, Body::from(data[..half].to_vec())).await;
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        if i % 2 == 1 {
            let wrong = B64.encode(Sha256::digest(b"not this chunk"));
            let r = app
                .call(
                    Request::patch(&path)
                        .header("tus-resumable", "1.0.0")
                        .header("upload-offset", half.to_string())
                        .header("content-type", "application/offset+octet-stream")
                        .header("upload-checksum", format!("sha256 {wrong}"))
                        .body(Body::from(data[half..].to_vec()))
                        .expect("request"),
                )
                .await;
            assert_eq!(r.status().as_u16(), 460);
        }
        let r = app
            .patch(&path, half, Body::from(data[half..].to_vec()))
            .await;
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        let rec = db::uploads::get_upload(&app.db.pool, uuid::Uuid::parse_str(&id).expect("uuid"))
            .await
            .expect("db")
            .expect("upload");
        let sha = hex::encode(Sha256::digest(data));
        assert_eq!(rec.sha256.as_deref(), Some(sha.as_str()), "{name}");
        truth.insert(id.clone(), sha.into());
        ids.push(id);
    }
    let post = |body: serde_json::Value| {
        Request::post("/api/v1/bundles")
            .header("content-type", "application/json")
            .body(Body::from(body.to_string()))
            .expect("request")
    };
    // One wrong digest, one for an upload that is not in the bundle.
    let mut wrong = truth.clone();
    wrong.insert(
        ids[0].clone(),
        hex::encode(Sha256::digest(b"other bytes")).into(),
    );
    let stranger = uuid::Uuid::new_v4().to_string();
    wrong.insert(stranger.clone(), hex::encode([0u8; 32]).into());
    let (status, v) = app
        .json(post(serde_json::json!({ "uploads": ids, "sha256": wrong })))
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    let mut locs: Vec<String> = v["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .filter_map(|e| e["location"].as_str().map(str::to_owned))
        .collect();
    locs.sort();
    let mut want = vec![format!("sha256.{}", ids[0]), format!("sha256.{stranger}")];
    want.sort();
    assert_eq!(locs, want, "{v}");
    let bundles: i64 = sqlx::query_scalar("SELECT count(*) FROM bundle")
        .fetch_one(&app.db.pool)
        .await
        .expect("db");
    assert_eq!(bundles, 0, "a refused bundle leaves no row");
    // The right digests: accepted, and the ingest takes them as the files' hashes.
    let (status, v) = app
        .json(post(serde_json::json!({ "uploads": ids, "sha256": truth })))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    let verdict = app.verdict(v["id"].as_i64().expect("id")).await;
    assert_eq!(verdict["state"], "accepted", "{verdict}");
    let direct = bundle::validate_bundle(&mut src.clone(), |_, _| Ok(())).expect("valid");
    let trip = db::trips::trip_by_digest(&app.db.pool, &direct.digest)
        .await
        .expect("db");
    assert!(
        trip.is_some(),
        "the trip's digest is the bundle's content digest"
    );
    app.stop().await;
}

/// A 0-byte file is complete at creation: its digest is the empty one, and a wrong
/// declared digest is refused.
#[tokio::test]
async fn an_empty_upload_carries_the_empty_digest() {
    let app = App::new().await;
    let path = app.create_upload("defects.csv", 0, None).await;
    let id = uuid::Uuid::parse_str(path.rsplit('/').next().expect("id")).expect("uuid");
    let rec = db::uploads::get_upload(&app.db.pool, id)
        .await
        .expect("db")
        .expect("upload");
    assert_eq!(rec.sha256, Some(hex::encode(Sha256::digest(b""))));
    assert!(rec.completed_at.is_some());
    let meta = format!(
        "filename {},sha256 {}",
        B64.encode("defects.csv"),
        B64.encode(hex::encode(Sha256::digest(b"x")))
    );
    let (status, v) = app
        .json(
            Request::post("/api/v1/uploads")
                .header("tus-resumable", "1.0.0")
                .header("upload-length", "0")
                .header("upload-metadata", meta)
                .body(Body::empty())
                .expect("request"),
        )
        .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
    assert_eq!(v["errors"][0]["location"], "metadata.sha256", "{v}");
    app.stop().await;
}
