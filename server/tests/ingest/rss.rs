//! A 2 GB recording uploaded end to end to the real `squatwatch serve` binary: the
//! server's peak RSS (VmHWM) stays under 200 MB through the upload and the bundle's
//! creation. The WAV is generated while it streams; nothing of its size is written by
//! the test. The worker's conversion of the same 2 GB is measured by
//! `bench/ingest/run 4167` (4167 s × 6 channels × 20 kHz × 4 B = 2.0 GB; a debug-build
//! worker needs ~15 min for it, too long here).

use std::time::Instant;

use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;

use crate::support::{header, request, serve, squatwatch};

const FS: u32 = 20_000;
const NCH: usize = 6;
const WAV_BYTES: u64 = 2_000_000_000;
const RSS_LIMIT_MB: f64 = 200.0;

fn vm_hwm_mb(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    let kb: f64 = s
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .expect("VmHWM");
    kb / 1024.0
}

fn upload(port: u16, name: &str, len: u64, body: impl FnMut(u64, &mut [u8])) -> String {
    let meta = format!("filename {}", B64.encode(name));
    let (st, resp) = request(
        port,
        &format!(
            "POST /api/v1/uploads HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\nUpload-Length: {len}\r\nUpload-Metadata: {meta}\r\n"
        ),
        0,
        |_, _| {},
    );
    assert_eq!(st, 201, "{resp}");
    let loc = header(&resp, "location").expect("location").to_owned();
    let (st, resp) = request(
        port,
        &format!(
            "PATCH {loc} HTTP/1.1\r\nHost: x\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\nContent-Type: application/offset+octet-stream\r\n"
        ),
        len,
        body,
    );
    assert_eq!(st, 204, "{resp}");
    loc.rsplit('/').next().expect("id").to_owned()
}

fn wav_header(data_len: u64) -> Vec<u8> {
    let mut h = Vec::new();
    let fmt_len = 16u32;
    h.extend_from_slice(b"RIFF");
    h.extend_from_slice(
        &(u32::try_from(4 + 8 + 16 + 8 + data_len).expect("< 4 GiB")).to_le_bytes(),
    );
    h.extend_from_slice(b"WAVEfmt ");
    h.extend_from_slice(&fmt_len.to_le_bytes());
    h.extend_from_slice(&3u16.to_le_bytes());
    h.extend_from_slice(&(NCH as u16).to_le_bytes());
    h.extend_from_slice(&FS.to_le_bytes());
    h.extend_from_slice(&(FS * NCH as u32 * 4).to_le_bytes());
    h.extend_from_slice(&(NCH as u16 * 4).to_le_bytes());
    h.extend_from_slice(&32u16.to_le_bytes());
    h.extend_from_slice(b"data");
    h.extend_from_slice(&(u32::try_from(data_len).expect("< 4 GiB")).to_le_bytes());
    h
}

#[tokio::test]
async fn two_gigabyte_upload_keeps_the_server_under_200_mb() {
    let bin = squatwatch();
    let db = crate::support::test_db().await;
    let dir = tempfile::tempdir().expect("tempdir");
    let (server, port) = serve(&bin, &db.url, dir.path());
    let start = Instant::now();

    let frame_bytes = (NCH * 4) as u64;
    let data_len = WAV_BYTES / frame_bytes * frame_bytes;
    let n_frames = data_len / frame_bytes;
    let duration = n_frames as f64 / f64::from(FS);
    let header_bytes = wav_header(data_len);
    let hlen = header_bytes.len() as u64;
    // A sine of period 64 frames on every channel: one precomputed block tiles the file.
    let block: Vec<u8> = (0..64)
        .flat_map(|k| {
            let v = (2.0 * std::f32::consts::PI * k as f32 / 64.0).sin();
            std::iter::repeat_n(v.to_le_bytes(), NCH).flatten()
        })
        .collect();
    let blen = block.len() as u64;
    let total = hlen + data_len;
    let wav_id = upload(port, "aba.wav", total, |at, buf| {
        let mut i = 0usize;
        while i < buf.len() {
            let p = at + i as u64;
            if p < hlen {
                buf[i] = header_bytes[p as usize];
                i += 1;
            } else {
                // Copy the rest of the current block period in one go.
                let k = ((p - hlen) % blen) as usize;
                let n = (block.len() - k).min(buf.len() - i);
                buf[i..i + n].copy_from_slice(&block[k..k + n]);
                i += n;
            }
        }
    });
    let channels: Vec<serde_json::Value> = bundle::fixture::SMW_CHANNELS
        .iter()
        .map(|(n, a, s, x, o)| serde_json::json!({"name": n, "axle": a, "side": s, "axis": x, "offset_m": o, "unit": "m/s^2", "scale": 1.0}))
        .collect();
    let trip = serde_json::json!({"format": "smw-trip/1", "vehicle": "SMW",
        "recorded_at": "2026-03-14T09:12:00Z", "sample_rate_hz": FS,
        "orientation": "forward", "channels": channels})
    .to_string();
    let mut pos = String::from("t_s,line,km,speed_kmh\n");
    for i in 0..=(duration * 10.0).ceil() as u64 {
        let t = i as f64 / 10.0;
        pos.push_str(&format!(
            "{t:.3},5510,{:.6},80.0\n",
            12.0 + 80.0 / 3600.0 * t
        ));
    }
    let small = |name: &str, text: &str| {
        let b = text.as_bytes().to_vec();
        upload(port, name, b.len() as u64, |at, buf| {
            buf.copy_from_slice(&b[at as usize..at as usize + buf.len()]);
        })
    };
    let ids = [
        wav_id,
        small("trip.json", &trip),
        small("position.csv", &pos),
    ];
    let body = serde_json::json!({ "uploads": ids }).to_string();
    let (st, resp) = request(
        port,
        "POST /api/v1/bundles HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n",
        body.len() as u64,
        |at, buf| buf.copy_from_slice(&body.as_bytes()[at as usize..at as usize + buf.len()]),
    );
    assert_eq!(st, 202, "{resp}");
    let bundle_id = resp
        .split("\"id\":")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .and_then(|v| v.trim().parse::<i64>().ok())
        .expect("bundle id");
    assert!(bundle_id > 0);
    let server_mb = vm_hwm_mb(server.0.id());
    eprintln!(
        "2 GB upload in {:.0} s; server peak RSS {server_mb:.0} MB",
        start.elapsed().as_secs_f64()
    );
    assert!(server_mb < RSS_LIMIT_MB, "server VmHWM {server_mb:.0} MB");
    // The upload landed whole: the stored parts add up to the declared length.
    let id = uuid::Uuid::parse_str(&ids[0]).expect("uuid");
    let parts = db::uploads::upload_parts(&db.pool, id).await.expect("db");
    assert_eq!(parts.iter().map(|p| p.length as u64).sum::<u64>(), total);
}
