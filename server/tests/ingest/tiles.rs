//! Spectrogram tiles and traces of an ingested synthetic recording: a linear chirp
//! (closed-form instantaneous frequency) plus one impulse.

use std::f64::consts::PI;

use bundle::SampleFormat;
use bundle::fixture::{FixtureSpec, wav_bytes};

use crate::support::{App, bytes};

const FS: u32 = 20_000;
const T: f64 = 110.0;
const F0: f64 = 2000.0;
const F1: f64 = 9000.0;
const IMPULSE_S: f64 = 20.0;
const IMPULSE: f64 = 1000.0;

fn chirp(i: usize) -> f64 {
    let t = i as f64 / f64::from(FS);
    (2.0 * PI * (F0 * t + (F1 - F0) * t * t / (2.0 * T))).sin()
}

fn signal(i: usize) -> f64 {
    let s0 = (IMPULSE_S * f64::from(FS)) as usize;
    chirp(i) + if i == s0 { IMPULSE } else { 0.0 }
}

/// The renderer's viridis table, rebuilt from the colour map itself.
fn lut() -> Vec<[u8; 3]> {
    (0..256)
        .map(|i| {
            let c = colorous::VIRIDIS.eval_continuous(f64::from(i) / 255.0);
            [c.r, c.g, c.b]
        })
        .collect()
}

/// Decodes a tile to quantised levels (row-major, 256 × 256) via the inverse LUT.
pub(crate) fn decode(png_bytes: &[u8]) -> (u32, u32, Vec<Option<u8>>) {
    let mut dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
    // Indexed tiles (palette) decode to RGB, tiles with transparency to RGBA.
    dec.set_transformations(png::Transformations::EXPAND);
    let mut r = dec.read_info().expect("png header");
    let mut buf = vec![0u8; r.output_buffer_size().expect("size")];
    let info = r.next_frame(&mut buf).expect("png data");
    let bpp = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        other => panic!("tile decodes to {other:?}"),
    };
    let lut = lut();
    let px = buf[..info.buffer_size()]
        .chunks_exact(bpp)
        .map(|p| {
            if bpp == 4 && p[3] == 0 {
                return None;
            }
            let (q, _) = lut
                .iter()
                .enumerate()
                .map(|(q, c)| {
                    let d: i32 = (0..3)
                        .map(|k| (i32::from(c[k]) - i32::from(p[k])).pow(2))
                        .sum();
                    (q, d)
                })
                .min_by_key(|&(_, d)| d)
                .expect("lut");
            Some(q as u8)
        })
        .collect();
    (info.width, info.height, px)
}

/// GET channel 0's tile `z`/`x` of `trip` (with `query`, e.g. `?band=…`): its status
/// and the decoded image (width, height, level per pixel).
async fn tile(
    app: &App,
    trip: i64,
    z: u32,
    x: u64,
    query: &str,
) -> (u16, (u32, u32, Vec<Option<u8>>)) {
    let r = app
        .get(
            &format!("/api/v1/trips/{trip}/channels/0/tiles/{z}/{x}.png{query}"),
            None,
        )
        .await;
    let status = r.status().as_u16();
    (status, decode(&bytes(r).await))
}

fn db(q: u8) -> f64 {
    -90.0 + 0.5 * f64::from(q)
}

#[tokio::test]
async fn tiles_show_the_chirp_on_its_rows_and_the_impulse_at_every_zoom() {
    let app = App::new().await;
    let spec = FixtureSpec {
        sample_rate_hz: FS,
        duration_s: T,
        channels: 1,
        with_defects: false,
        ..Default::default()
    };
    let mut src = spec.build();
    let data: Vec<f64> = (0..spec.n_frames()).map(signal).collect();
    src.insert(
        "aba.wav",
        wav_bytes(SampleFormat::Float32, false, 1, FS, &data),
    );
    let b = app.submit(&src).await;
    let v = app.verdict(b).await;
    assert_eq!(v["state"], "accepted", "{v}");
    let trip = v["trip_id"].as_i64().expect("trip");

    let r = app.get(&format!("/api/v1/trips/{trip}"), None).await;
    let meta: serde_json::Value = serde_json::from_slice(&bytes(r).await).expect("json");
    let zmax = meta["tiles"]["zmax"].as_u64().expect("zmax") as u32;
    let n_frames = meta["tiles"]["stft_frames"].as_u64().expect("frames");
    // Closed form: (n − 1024) / 256 + 1 frames; zmax = ceil(log2(ceil(frames / 256))).
    assert_eq!(n_frames, (spec.n_frames() as u64 - 1024) / 256 + 1);
    assert!(1u64 << zmax >= n_frames.div_ceil(256));
    assert!((1u64 << (zmax - 1)) < n_frames.div_ceil(256));

    let row_hz = 10_000.0 / 256.0;
    let row_of = |f: f64| ((10_000.0 - f) / row_hz).floor() as usize;
    let low_row = row_of(500.0); // far below the chirp's 2 kHz start

    // Impulse: the frame whose window centre is nearest to it.
    let s0 = IMPULSE_S * f64::from(FS);
    let f_imp = ((s0 - 512.0) / 256.0).round() as u64;
    for z in 0..=zmax {
        let g = 1u64 << (zmax - z);
        let col = f_imp / g;
        let (x, c) = (col / 256, (col % 256) as usize);
        let (status, (w, h, px)) = tile(&app, trip, z, x, "").await;
        assert_eq!(status, 200, "z={z}");
        assert_eq!((w, h), (256, 256), "tile size at z={z}");
        let at = |row: usize, col: usize| px[row * 256 + col];
        // Closed form: an impulse A at the window centre has PSD 2A²/(fs·Σw²) = −5.8 dB
        // in every bin; the brightest frame of the column is within 1.5 dB of it.
        let lit = (c.saturating_sub(1)..=(c + 1).min(255))
            .filter_map(|cc| at(low_row, cc))
            .map(db)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(lit > -12.0, "z={z}: impulse at 500 Hz reads {lit} dB");
        // Elsewhere at 500 Hz only Hann leakage of the chirp 1.5 kHz away: near the floor.
        let dark = (0..256)
            .filter(|&cc| cc + 3 < c || cc > c + 3)
            .filter_map(|cc| at(low_row, cc))
            .map(db)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(dark < -50.0, "z={z}: background at 500 Hz reads {dark} dB");
    }

    // The stored pyramid against the samples: a tile at g frames per pixel, read from
    // a stored level, equals the maximum over each g columns of the finest tiles,
    // which are computed from the samples by the STFT on demand (levels are monotone
    // in power, so max-then-quantise = quantise-then-max, exactly).
    for z in [zmax - 1, zmax - 3] {
        let g = 1usize << (zmax - z);
        let (_, (_, _, coarse)) = tile(&app, trip, z, 1, "").await;
        let mut fine: Vec<Vec<Option<u8>>> = Vec::new();
        for xf in g..2 * g {
            fine.push(tile(&app, trip, zmax, xf as u64, "").await.1.2);
        }
        for row in 0..256 {
            for c in 0..256 {
                let want = (c * g..(c + 1) * g)
                    .filter_map(|f| fine[f / 256][row * 256 + f % 256])
                    .max();
                assert_eq!(coarse[row * 256 + c], want, "z={z} row {row} col {c}");
            }
        }
    }

    // Chirp rows at full zoom: the brightest row of a column is the row of the
    // instantaneous frequency at the frame centre, ±1 row (Hann main lobe ±2 bins).
    let x = 20u64;
    let (_, (_, _, px)) = tile(&app, trip, zmax, x, "").await;
    for c in (0..256).step_by(17) {
        let frame = x * 256 + c as u64;
        let t = (512.0 + 256.0 * frame as f64) / f64::from(FS);
        let f = F0 + (F1 - F0) * t / T;
        let best = (0..256)
            .max_by_key(|&row| px[row * 256 + c].unwrap_or(0))
            .expect("rows");
        assert!(
            best.abs_diff(row_of(f)) <= 1,
            "column {c}: brightest row {best}, chirp at {f:.0} Hz is row {}",
            row_of(f)
        );
    }

    // A band: 4-6 kHz; the chirp passes 5 kHz at t = T·3/7; its row is the middle.
    let t5 = T * (5000.0 - F0) / (F1 - F0);
    let frame = ((t5 * f64::from(FS) - 512.0) / 256.0).round() as u64;
    let (x, c) = (frame / 256, (frame % 256) as usize);
    let (_, (_, _, px)) = tile(&app, trip, zmax, x, "?band=4000-6000").await;
    let best = (0..256)
        .max_by_key(|&row| px[row * 256 + c].unwrap_or(0))
        .expect("rows");
    assert!(
        best.abs_diff(128) <= 3,
        "5 kHz in the 4-6 kHz band at row {best}"
    );

    // Bad parameters are 422/404 problems, never 500.
    for (uri, status) in [
        // A zoom past the deepest is a tile that does not exist, as x past the last.
        (
            format!("/api/v1/trips/{trip}/channels/0/tiles/{}/0.png", zmax + 1),
            404,
        ),
        (
            format!("/api/v1/trips/{trip}/channels/0/tiles/0/0.png?band=9000-100"),
            422,
        ),
        (
            format!("/api/v1/trips/{trip}/channels/0/tiles/0/99.png"),
            404,
        ),
        (
            format!("/api/v1/trips/{trip}/channels/5/tiles/0/0.png"),
            404,
        ),
        (
            format!("/api/v1/trips/{trip}/channels/0/tiles/0/abc.png"),
            422,
        ),
    ] {
        let r = app.get(&uri, None).await;
        assert_eq!(r.status().as_u16(), status, "{uri}");
        assert_eq!(r.headers()["content-type"], "application/problem+json");
    }
    app.stop().await;
}

/// A 25 s one-channel trip of [`signal`], ingested; its id.
async fn short_trip(app: &App) -> i64 {
    let spec = FixtureSpec {
        sample_rate_hz: FS,
        duration_s: 25.0,
        channels: 1,
        with_defects: false,
        ..Default::default()
    };
    let mut src = spec.build();
    let data: Vec<f64> = (0..spec.n_frames()).map(signal).collect();
    src.insert(
        "aba.wav",
        wav_bytes(SampleFormat::Float32, false, 1, FS, &data),
    );
    let b = app.submit(&src).await;
    app.verdict(b).await["trip_id"].as_i64().expect("trip")
}

#[tokio::test]
async fn tiles_and_traces_are_immutable_with_strong_etags() {
    let app = App::new().await;
    let trip = short_trip(&app).await;

    for uri in [
        format!("/api/v1/trips/{trip}/channels/0/tiles/0/0.png"),
        format!("/api/v1/trips/{trip}/channels/0/trace?t0_s=19.9&t1_s=20.1&px=100"),
    ] {
        let r = app.get(&uri, None).await;
        assert_eq!(r.status(), 200, "{uri}");
        let etag = r.headers()["etag"].to_str().expect("ascii").to_owned();
        assert!(etag.starts_with('"'), "strong ETag, got {etag}");
        let cc = r.headers()["cache-control"]
            .to_str()
            .expect("ascii")
            .to_owned();
        assert!(cc.contains("immutable"), "{cc}");
        let first = bytes(r).await;
        let r = app.get(&uri, Some(&etag)).await;
        assert_eq!(r.status(), 304, "{uri}");
        assert!(bytes(r).await.is_empty());
        // Served again (from the cache): identical bytes.
        let r = app.get(&uri, None).await;
        assert_eq!(bytes(r).await, first, "{uri}");
    }

    // Zoomed out: envelope of 16² samples per point; the impulse is the maximum.
    let r = app
        .get(
            &format!("/api/v1/trips/{trip}/channels/0/trace?t0_s=19.9&t1_s=20.1&px=100"),
            None,
        )
        .await;
    let t: serde_json::Value = serde_json::from_slice(&bytes(r).await).expect("json");
    assert_eq!(t["level"], 2);
    let mx = t["max"]
        .as_array()
        .expect("max")
        .iter()
        .filter_map(serde_json::Value::as_f64)
        .fold(f64::NEG_INFINITY, f64::max);
    assert!((mx - IMPULSE).abs() <= 1.0 + 1e-3, "impulse max {mx}");
    assert!(t["max"].as_array().expect("max").len() <= 100);
    // Speed and km of the window: the fixture runs at 80 km/h.
    let pos = t["position"].as_array().expect("position");
    assert!(pos.len() >= 2);
    for p in pos {
        assert!((p["speed_kmh"].as_f64().expect("speed") - 80.0).abs() < 0.05);
        assert!(p["t_s"].as_f64().expect("t") >= 19.7 && p["t_s"].as_f64().expect("t") <= 20.3);
    }

    // Zoomed in: raw samples, equal to the closed form within f32 rounding.
    let r = app
        .get(
            &format!("/api/v1/trips/{trip}/channels/0/trace?t0_s=20&t1_s=20.001&px=1000"),
            None,
        )
        .await;
    let t: serde_json::Value = serde_json::from_slice(&bytes(r).await).expect("json");
    assert_eq!(t["level"], 0);
    let first = t["first_sample"].as_u64().expect("first") as usize;
    let samples = t["samples"].as_array().expect("samples");
    assert_eq!(samples.len(), 20);
    for (i, s) in samples.iter().enumerate() {
        let want = signal(first + i);
        let got = s.as_f64().expect("number");
        assert!(
            (got - want).abs() <= 1e-6 * want.abs().max(1.0),
            "sample {i}: {got} vs {want}"
        );
    }
    // Invalid windows are listed problems.
    let r = app
        .get(
            &format!("/api/v1/trips/{trip}/channels/0/trace?t0_s=x&px=0"),
            None,
        )
        .await;
    assert_eq!(r.status(), 422);
    app.stop().await;
}

#[tokio::test]
async fn only_default_band_tiles_are_stored_so_requests_cannot_fill_the_disk() {
    let app = App::new().await;
    let trip = short_trip(&app).await;
    let stored_tiles = || {
        app.blob_files()
            .into_iter()
            .filter(|f| f.contains("/tiles/") && f.ends_with(".png"))
            .count()
    };
    let before = stored_tiles();
    // Distinct bands: each renders (200), none is written to the blob store.
    for k in 0..4 {
        let (status, _) = tile(&app, trip, 0, 0, &format!("?band={k}-{}", 5000 + k)).await;
        assert_eq!(status, 200, "band {k}");
    }
    // The default band's tile is stored (the write is in the background).
    let (status, default_px) = tile(&app, trip, 0, 0, "").await;
    assert_eq!(status, 200);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while stored_tiles() < before + 1 && std::time::Instant::now() < deadline {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(
        stored_tiles(),
        before + 1,
        "only the default band's tile is stored"
    );
    // A non-default band equal to the default one renders the same image.
    let (_, explicit) = tile(&app, trip, 0, 0, &format!("?band=0-{}", FS / 2)).await;
    assert_eq!(explicit, default_px);
    assert_eq!(stored_tiles(), before + 1);
    app.stop().await;
}
