//! Limits against abuse on the upload path: what a request may claim is refused
//! before any byte or row is stored.

use axum::body::Body;
use axum::http::{Request, StatusCode};
use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;

use crate::support::App;

async fn create(app: &App, filename: &str, length: u64) -> (StatusCode, serde_json::Value) {
    app.json(
        Request::post("/api/v1/uploads")
            .header("tus-resumable", "1.0.0")
            .header("upload-length", length.to_string())
            .header(
                "upload-metadata",
                format!("filename {}", B64.encode(filename)),
            )
            .body(Body::empty())
            .expect("request"),
    )
    .await
}

async fn uploads(app: &App) -> i64 {
    sqlx::query_scalar("SELECT count(*) FROM upload")
        .fetch_one(&app.db.pool)
        .await
        .expect("count")
}

/// Each role's file may be as large as the bundle format allows and not a byte more:
/// a `trip.json` declared as 64 GiB used to be accepted (201).
#[tokio::test]
async fn each_role_is_refused_at_creation_beyond_its_format_limit() {
    let app = App::without_worker().await;
    for (name, limit) in [
        ("trip.json", bundle::MAX_TRIP_JSON_BYTES),
        ("position.csv", bundle::MAX_POSITION_CSV_BYTES),
        ("defects.csv", bundle::MAX_DEFECTS_CSV_BYTES),
        ("aba-001.wav", bundle::MAX_WAV_SEGMENT_BYTES),
        ("run.tar", server::MAX_UPLOAD_BYTES),
    ] {
        let before = uploads(&app).await;
        let (status, v) = create(&app, name, limit + 1).await;
        assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{name}: {v}");
        assert!(
            v["detail"]
                .as_str()
                .is_some_and(|d| d.contains(&limit.to_string())),
            "{name}: {v}"
        );
        assert_eq!(uploads(&app).await, before, "{name}: nothing stored");
        // At the limit the size is fine; only the free space may still refuse it.
        let (status, v) = create(&app, name, limit).await;
        assert!(
            status == StatusCode::CREATED || status == StatusCode::INSUFFICIENT_STORAGE,
            "{name} at its limit: {status} {v}"
        );
    }
    app.stop().await;
}

/// A NUL or another control character in a metadata value is the client's error
/// (422 naming the header), not the database's (500).
#[tokio::test]
async fn control_characters_in_metadata_are_refused_with_422() {
    let app = App::without_worker().await;
    for name in ["trip\0.json", "aba\u{1b}.wav"] {
        let (status, v) = create(&app, name, 10).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{name:?}: {v}");
        let locs = crate::support::error_locations(&v);
        assert!(locs.contains(&"header.Upload-Metadata"), "{locs:?}");
    }
    assert_eq!(uploads(&app).await, 0);
    app.stop().await;
}
