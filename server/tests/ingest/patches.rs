//! PATCHes that race, against the real `squatwatch serve` over TCP: two at one offset
//! (a retry sent while the first still streams), and a client that goes away
//! mid-body. Truth: the bytes stored equal the file, byte for byte, and the server's
//! digest of the complete upload is the file's SHA-256 (computed here with `sha2`).

use std::sync::{Arc, Barrier};
use std::time::Duration;

use bundle::fixture::FixtureSpec;
use rand::{RngCore, SeedableRng};
use sha2::{Digest, Sha256};

use crate::support::{
    Kill, create_upload, files, get_json, head_offset, patch_expecting, post_json_to, serve,
    squatwatch, stored_samples_are, work,
};

/// Two PATCHes of `body` at `offset`, sent at the same instant from two threads; their
/// statuses, sorted.
fn race(port: u16, path: &str, offset: u64, body: &[u8]) -> Vec<u16> {
    let start = Arc::new(Barrier::new(2));
    let body = Arc::new(body.to_vec());
    let sends: Vec<_> = (0..2)
        .map(|_| {
            let (start, body, path) = (start.clone(), body.clone(), path.to_owned());
            std::thread::spawn(move || {
                start.wait();
                patch_expecting(port, &path, offset, &body)
            })
        })
        .collect();
    let mut statuses: Vec<u16> = sends
        .into_iter()
        .map(|t| {
            let (status, resp) = t.join().expect("thread");
            assert!(matches!(status, 204 | 409), "{resp}");
            status
        })
        .collect();
    statuses.sort_unstable();
    statuses
}

/// The bytes of the upload as stored: its recorded parts, read back in order; and
/// every blob in its folder, which must be exactly those parts (a refused PATCH leaves
/// nothing behind).
async fn stored(db: &db::testing::TestDb, blob_dir: &std::path::Path, path: &str) -> Vec<u8> {
    let id = uuid::Uuid::parse_str(path.rsplit('/').next().expect("id")).expect("uuid");
    let parts = db::uploads::upload_parts(&db.pool, id).await.expect("db");
    let mut bytes = Vec::new();
    let mut keys = Vec::new();
    for p in &parts {
        assert_eq!(p.offset as usize, bytes.len(), "parts are contiguous");
        let b = std::fs::read(blob_dir.join(&p.blob_key))
            .unwrap_or_else(|e| panic!("part {} at {}: {e}", p.blob_key, p.offset));
        assert_eq!(b.len() as i64, p.length);
        bytes.extend_from_slice(&b);
        keys.push(
            p.blob_key
                .strip_prefix(&format!("{}/", db::uploads::upload_folder(id)))
                .expect("in the upload's folder")
                .to_owned(),
        );
    }
    keys.sort();
    assert_eq!(
        files(&blob_dir.join(db::uploads::upload_folder(id))),
        keys,
        "the upload's folder holds its recorded parts only"
    );
    bytes
}

/// The server's whole-file digest of a complete upload.
async fn server_digest(db: &db::testing::TestDb, path: &str) -> Option<String> {
    let id = uuid::Uuid::parse_str(path.rsplit('/').next().expect("id")).expect("uuid");
    let u = db::uploads::get_upload(&db.pool, id)
        .await
        .expect("db")
        .expect("upload");
    u.completed_at.and(u.sha256)
}

/// Twenty times: two identical 8 MiB PATCHes at offset 0 race; one is stored and the
/// other refused (409), the stored bytes are the file's first 8 MiB, and a retry from
/// the offset `HEAD` gives completes the upload with the file's digest. (Before each
/// attempt had its blob of its own, the loser deleted the winner's blob: the upload
/// ended at its full offset with no bytes stored.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn racing_patches_at_one_offset_keep_every_byte_and_one_is_refused() {
    let bin = squatwatch();
    let db = crate::support::test_db().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let (_server, port) = serve(&bin, &db.url, dir.path());
    let blob_dir = dir.path().join("blobs");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    const FIRST: usize = 8 << 20;
    for round in 0..20 {
        let mut file = vec![0u8; FIRST + (2 << 20) + round * 4099];
        rng.fill_bytes(&mut file);
        let path = create_upload(port, "aba.wav", file.len() as u64);
        let statuses = tokio::task::spawn_blocking({
            let (path, first) = (path.clone(), file[..FIRST].to_vec());
            move || race(port, &path, 0, &first)
        })
        .await
        .expect("join");
        assert_eq!(statuses, [204, 409], "round {round}");
        assert_eq!(head_offset(port, &path), FIRST as u64, "round {round}");
        assert_eq!(
            stored(&db, &blob_dir, &path).await,
            file[..FIRST],
            "round {round}"
        );
        let (status, resp) = patch_expecting(port, &path, FIRST as u64, &file[FIRST..]);
        assert_eq!(status, 204, "round {round}: {resp}");
        assert_eq!(stored(&db, &blob_dir, &path).await, file, "round {round}");
        assert_eq!(
            server_digest(&db, &path).await,
            Some(hex::encode(Sha256::digest(&file))),
            "round {round}"
        );
    }
}

/// Six bundles whose every file is sent by two racing PATCHes are all accepted, their
/// recordings stored sample for sample as the fixture's closed form (before the fix
/// all six were rejected: their WAVs were lost).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bundles_sent_with_racing_patches_are_accepted_whole() {
    let bin = squatwatch();
    let db = crate::support::test_db().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let (_server, port) = serve(&bin, &db.url, dir.path());
    let blob_dir = dir.path().join("blobs");
    let _worker: Kill = work(&bin, &db.url, &blob_dir, &dir.path().join("work.log"), &[]);
    let mut bundles = Vec::new();
    for k in 0..6 {
        let spec = FixtureSpec {
            sample_rate_hz: 20_000,
            duration_s: 10.0 + k as f64,
            channels: 4,
            km0: 12.0 + k as f64,
            ..Default::default()
        };
        let src = spec.build();
        let mut ids = Vec::new();
        for (name, bytes) in &src.files {
            let path = create_upload(port, name, bytes.len() as u64);
            let statuses = tokio::task::spawn_blocking({
                let (path, bytes) = (path.clone(), bytes.clone());
                move || race(port, &path, 0, &bytes)
            })
            .await
            .expect("join");
            assert_eq!(statuses, [204, 409], "bundle {k}, {name}");
            ids.push(path.rsplit('/').next().expect("id").to_owned());
        }
        let (status, v) = post_json_to(
            port,
            "/api/v1/bundles",
            &serde_json::json!({ "uploads": ids }),
        );
        assert_eq!(status, 202, "{v}");
        bundles.push((v["id"].as_i64().expect("bundle id"), spec));
    }
    let blobs = blob::BlobStore::open(&blob::BlobConfig::Local {
        root: blob_dir.clone(),
        direct_io: true,
    })
    .expect("blobs");
    for (id, spec) in &bundles {
        let mut v = serde_json::Value::Null;
        for _ in 0..1200 {
            v = get_json(port, &format!("/api/v1/bundles/{id}")).1;
            if v["state"] != "queued" && v["state"] != "validating" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert_eq!(v["state"], "accepted", "bundle {id}: {v}");
        stored_samples_are(&blobs, &bundle::layout::prefix(*id), spec).await;
    }
}

/// A PATCH holds its upload while it streams: a second one at the same offset is
/// refused at once (409) and stores nothing. When the first one's client goes away
/// mid-body, the bytes that arrived are kept (tus core: no chunk checksum), its claim
/// ends, and the upload resumes from the offset `HEAD` gives.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_patch_in_flight_holds_its_upload_until_its_client_goes() {
    use std::io::Write;
    let bin = squatwatch();
    let db = crate::support::test_db().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let (_server, port) = serve(&bin, &db.url, dir.path());
    let blob_dir = dir.path().join("blobs");
    let mut file = vec![0u8; 4 << 20];
    rand_chacha::ChaCha8Rng::seed_from_u64(7).fill_bytes(&mut file);
    let sent = 1 << 20;
    let path = create_upload(port, "aba.wav", file.len() as u64);

    // The first PATCH announces the whole file, sends a quarter of it and stalls.
    let mut first = std::net::TcpStream::connect(("127.0.0.1", port)).expect("connect");
    write!(
        first,
        "PATCH {path} HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n\
         Authorization: {}\r\n\
         Content-Type: application/offset+octet-stream\r\nContent-Length: {}\r\n\r\n",
        crate::support::admin_bearer(),
        file.len()
    )
    .expect("head");
    first.write_all(&file[..sent]).expect("body");
    first.flush().expect("flush");
    // Until the server has taken those bytes (the blob grows as they arrive).
    let folder = blob_dir.join(db::uploads::upload_folder(
        uuid::Uuid::parse_str(path.rsplit('/').next().expect("id")).expect("uuid"),
    ));
    let t0 = std::time::Instant::now();
    while files(&folder).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the first PATCH never started"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let (status, resp) = patch_expecting(port, &path, 0, &file);
    assert_eq!(status, 409, "{resp}");
    assert!(resp.contains("in flight"), "{resp}");
    assert_eq!(head_offset(port, &path), 0);

    // Its client goes away: the quarter that arrived is the upload's first part.
    drop(first);
    let t0 = std::time::Instant::now();
    while head_offset(port, &path) != sent as u64 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the bytes that arrived were not kept"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(stored(&db, &blob_dir, &path).await, file[..sent]);
    let (status, resp) = patch_expecting(port, &path, sent as u64, &file[sent..]);
    assert_eq!(status, 204, "{resp}");
    assert_eq!(stored(&db, &blob_dir, &path).await, file);
    assert_eq!(
        server_digest(&db, &path).await,
        Some(hex::encode(Sha256::digest(&file)))
    );
}
