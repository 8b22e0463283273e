//! Spectrogram tiles of a [`RecordedChannel`]: the request's checks, the caches (memory,
//! and the blob store for the default band), and the drawing from the stored pyramid
//! or from the samples.

use std::collections::HashMap;
use std::sync::{Arc, LazyLock};

use axum::body::Body;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use bundle::layout;
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use signal::{Stft, StftParams};

use super::{
    BLOCK_FRAMES, DEFAULT_BAND_HI_HZ, RENDER_VERSION, RecordedChannel, TILE_HEIGHT_PX, TileCaches,
    bad, etag_of, immutable, not_modified, parse_pos,
};
use crate::{ApiError, AppState};

/// Colour maps (perceptually uniform).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ColorMap {
    Viridis,
    Inferno,
}

static LUTS: LazyLock<[[u8; 768]; 2]> = LazyLock::new(|| {
    let mk = |g: colorous::Gradient| {
        let mut lut = [0u8; 768];
        for i in 0..256usize {
            #[allow(clippy::cast_precision_loss)]
            let c = g.eval_continuous(i as f64 / 255.0);
            lut[3 * i..3 * i + 3].copy_from_slice(&[c.r, c.g, c.b]);
        }
        lut
    };
    [mk(colorous::VIRIDIS), mk(colorous::INFERNO)]
});

/// Tile query parameters.
#[derive(Debug, Deserialize)]
pub struct TileQuery {
    /// `lo-hi` in Hz, default `0-10000` (clipped to Nyquist).
    pub band: Option<String>,
    pub cmap: Option<ColorMap>,
}

/// A validated tile request.
#[derive(Debug, Clone)]
struct TileSpec {
    z: u32,
    x: u64,
    lo_hz: f64,
    hi_hz: f64,
    cmap: ColorMap,
    fs: f64,
    n_samples: u64,
    n_frames: u64,
    ch: usize,
    prefix: String,
    spectro_levels: u32,
    /// Frames per row of the channel's spectrogram level 0.
    spectro_base_frames: u64,
    stft: Arc<Stft<f32>>,
    digest: String,
}

fn parse_band(raw: Option<&str>, nyquist: f64) -> Result<(f64, f64), ApiError> {
    let Some(raw) = raw else {
        return Ok((0.0, DEFAULT_BAND_HI_HZ.min(nyquist)));
    };
    let (a, b) = raw
        .split_once('-')
        .ok_or_else(|| bad("query.band", "expected lo-hi in Hz, e.g. 0-10000"))?;
    let lo: f64 = a
        .trim()
        .parse()
        .map_err(|_| bad("query.band", "lo is not a number"))?;
    let hi: f64 = b
        .trim()
        .parse()
        .map_err(|_| bad("query.band", "hi is not a number"))?;
    if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi > lo && hi <= nyquist) {
        return Err(bad(
            "query.band",
            format!("need 0 <= lo < hi <= {nyquist} Hz (Nyquist), got {lo}-{hi}"),
        ));
    }
    Ok((lo, hi))
}

/// In-memory LRU of byte blobs (rendered tiles, frame blocks), bounded by bytes.
pub(super) struct TileCache {
    map: HashMap<String, (Bytes, u64)>,
    budget: usize,
    bytes: usize,
    tick: u64,
}

impl TileCache {
    pub(super) fn with_budget(budget: usize) -> Self {
        Self {
            map: HashMap::new(),
            budget,
            bytes: 0,
            tick: 0,
        }
    }

    fn get(&mut self, k: &str) -> Option<Bytes> {
        self.tick += 1;
        let t = self.tick;
        self.map.get_mut(k).map(|e| {
            e.1 = t;
            e.0.clone()
        })
    }
    fn put(&mut self, k: String, v: Bytes) {
        self.tick += 1;
        self.bytes += v.len();
        if let Some(old) = self.map.insert(k, (v, self.tick)) {
            self.bytes -= old.0.len();
        }
        while self.bytes > self.budget {
            let Some(oldest) = self
                .map
                .iter()
                .min_by_key(|(_, (_, t))| *t)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some((b, _)) = self.map.remove(&oldest) {
                self.bytes -= b.len();
            }
        }
    }
}

/// Tile `z`/`x` (`x` with its `.png`) of `rec`.
pub(crate) async fn tile_of(
    state: &AppState,
    rec: &RecordedChannel,
    z_raw: &str,
    x_raw: &str,
    q: &TileQuery,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let z: u32 = parse_pos(z_raw, "path.z")?;
    let x_str = x_raw
        .strip_suffix(".png")
        .ok_or_else(|| bad("path.x", "tiles end in .png"))?;
    let x: u64 = parse_pos(x_str, "path.x")?;
    let fs = rec.sample_rate_hz;
    let (lo_hz, hi_hz) = parse_band(q.band.as_deref(), fs / 2.0)?;
    let cmap = q.cmap.unwrap_or(ColorMap::Viridis);
    let n_samples = rec.n_samples;
    let n_frames = StftParams::tiles(1.0).n_frames(n_samples);
    if n_frames == 0 {
        return Err(ApiError::not_found(
            "tiles of a recording shorter than one STFT window",
        ));
    }
    let zmax = layout::zmax(n_frames);
    if z > zmax {
        return Err(ApiError::not_found(format!(
            "tile z={z} (zoom levels are 0..={zmax})"
        )));
    }
    let g = layout::frames_per_px(n_frames, z);
    let tiles = n_frames.div_ceil(g * layout::TILE_WIDTH_PX);
    if x >= tiles {
        return Err(ApiError::not_found(format!(
            "tile x={x} at z={z} (there are {tiles})"
        )));
    }
    let parts = format!(
        "c{}-z{z}-x{x}-b{lo_hz}-{hi_hz}-{}",
        rec.ch,
        if cmap == ColorMap::Viridis { "v" } else { "i" }
    );
    let etag = etag_of(&rec.digest, &parts);
    if not_modified(headers, &etag) {
        return Ok(immutable(StatusCode::NOT_MODIFIED.into_response(), &etag));
    }
    let cache_key = format!("tiles/{}/{parts}-r{RENDER_VERSION}.png", rec.digest);
    // Only the default band's tiles are kept in the blob store: any other band is a
    // client's choice of two numbers, and persisting each would let requests fill the
    // disk. Those live in the memory cache (bounded by bytes) only.
    let persisted = q.band.is_none();
    let cached = state
        .tiles
        .tiles
        .lock()
        .ok()
        .and_then(|mut m| m.get(&cache_key));
    let stored = match (&cached, persisted) {
        (None, true) => match state.blobs.get(&cache_key).await {
            Ok(b) => Some(b),
            Err(blob::BlobError::NotFound { .. }) => None,
            Err(e) => return Err(e.into()),
        },
        _ => None,
    };
    let png = if let Some(b) = cached {
        b
    } else if let Some(b) = stored {
        if let Ok(mut m) = state.tiles.tiles.lock() {
            m.put(cache_key.clone(), b.clone());
        }
        b
    } else {
        let spec = TileSpec {
            z,
            x,
            lo_hz,
            hi_hz,
            cmap,
            fs,
            n_samples,
            n_frames,
            ch: rec.ch,
            prefix: rec.prefix.clone(),
            spectro_levels: rec.spectro_levels,
            spectro_base_frames: rec.spectro_base_frames,
            stft: state.tiles.plan(fs)?,
            digest: rec.digest.clone(),
        };
        let png = render(&state.blobs, &state.tiles, spec).await?;
        if let Ok(mut m) = state.tiles.tiles.lock() {
            m.put(cache_key.clone(), png.clone());
        }
        if persisted {
            let (blobs, key, b) = (state.blobs.clone(), cache_key, png.clone());
            tokio::spawn(async move {
                if let Err(e) = blobs.put(&key, b).await {
                    tracing::warn!(error = %e, "caching a tile");
                }
            });
        }
        png
    };
    let mut r = (StatusCode::OK, Body::from(png)).into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
    Ok(immutable(r, &etag))
}

/// Per pixel column, the quantised level of each image row (`rows[r]` = the bin range
/// row `r` shows, maximum over it); `None` beyond the recording. Levels are monotone
/// in power, so the maximum is taken before quantising (over power) or after (over
/// stored levels) with the same result.
async fn columns(
    blobs: &blob::BlobStore,
    caches: &TileCaches,
    s: &TileSpec,
    rows: Vec<(usize, usize)>,
) -> Result<Vec<Option<Vec<u8>>>, ApiError> {
    let n_bins = s.stft.n_bins();
    let w = layout::TILE_WIDTH_PX;
    let g = layout::frames_per_px(s.n_frames, s.z);
    let col0 = s.x * w;
    let cols_total = s.n_frames.div_ceil(g);
    let n_cols = (cols_total - col0).min(w);
    let mut out: Vec<Option<Vec<u8>>> = vec![None; usize::try_from(w).unwrap_or(256)];
    let base = s.spectro_base_frames;
    if base > 0 && g >= base && s.spectro_levels > 0 {
        // Stored pyramid: level k has exactly g frames per row.
        let k = (g / base).trailing_zeros();
        if k < s.spectro_levels {
            let key = layout::spectro_key(&s.prefix, s.ch, k);
            let row_bytes = n_bins as u64;
            let n_rows = layout::rows(s.n_frames, base, k);
            let end = (col0 + n_cols).min(n_rows);
            let bytes = blobs
                .get_range_uncached(&key, col0 * row_bytes..end * row_bytes)
                .await?;
            for (i, col) in bytes.chunks_exact(n_bins).enumerate() {
                out[i] = Some(
                    rows.iter()
                        .map(|&(k0, k1)| col[k0..k1].iter().copied().max().unwrap_or(0))
                        .collect(),
                );
            }
            return Ok(out);
        }
    }
    // Fine zoom: per-frame row levels by blocks (cached), max over g frames per column.
    let f0 = col0 * g;
    let f1 = ((col0 + n_cols) * g).min(s.n_frames);
    let (b0, b1) = (f0 / BLOCK_FRAMES, f1.div_ceil(BLOCK_FRAMES));
    let block_key = |b: u64| format!("{}/c{}/b{}-{}/f{b}", s.digest, s.ch, s.lo_hz, s.hi_hz);
    let mut blocks: Vec<Option<Bytes>> = match caches.blocks.lock() {
        Ok(mut m) => (b0..b1).map(|b| m.get(&block_key(b))).collect(),
        Err(_) => vec![None; usize::try_from(b1 - b0).unwrap_or(0)],
    };
    let missing: Vec<u64> = (b0..b1)
        .zip(&blocks)
        .filter(|(_, v)| v.is_none())
        .map(|(b, _)| b)
        .collect();
    if let (Some(&m0), Some(&m1)) = (missing.first(), missing.last()) {
        let p = *s.stft.params();
        let (win, hop) = (p.window_len as u64, p.hop as u64);
        let fa = m0 * BLOCK_FRAMES;
        let fb = ((m1 + 1) * BLOCK_FRAMES).min(s.n_frames);
        let a = fa * hop;
        let b = ((fb - 1) * hop + win).min(s.n_samples);
        let key = layout::sample_key(&s.prefix, s.ch);
        let raw = blobs.get_range_uncached(&key, a * 4..b * 4).await?;
        let samples = bundle::store::read_samples(&raw, 0, b - a)
            .map_err(|e| ApiError::Unavailable(format!("recording store: {e}")))?;
        let (stft, todo, n_frames) = (s.stft.clone(), missing.clone(), s.n_frames);
        let computed = tokio::task::spawn_blocking(move || -> Result<Vec<Bytes>, String> {
            let quant = layout::quantizer();
            let mut scratch = stft.make_scratch();
            let mut power = Vec::new();
            todo.iter()
                .map(|&blk| {
                    // A block starts at an even frame, so its frames pair as the ingest
                    // paired them (`Stft::frames_power_into`): the same powers, bit for bit.
                    let fs = blk * BLOCK_FRAMES..((blk + 1) * BLOCK_FRAMES).min(n_frames);
                    let at = usize::try_from(fs.start * hop - a).unwrap_or(0);
                    let len =
                        usize::try_from((fs.end - fs.start - 1) * hop).unwrap_or(0) + p.window_len;
                    power.resize(
                        usize::try_from(fs.end - fs.start).unwrap_or(0) * n_bins,
                        0.0,
                    );
                    stft.frames_power_into(&samples[at..at + len], &mut power, &mut scratch)
                        .map_err(|e| e.to_string())?;
                    let mut levels = Vec::with_capacity(rows.len() * BLOCK_FRAMES as usize);
                    for frame in power.chunks_exact(n_bins) {
                        levels.extend(rows.iter().map(|&(k0, k1)| {
                            quant.level(frame[k0..k1].iter().copied().fold(0.0, f32::max))
                        }));
                    }
                    Ok(Bytes::from(levels))
                })
                .collect()
        })
        .await
        .map_err(|e| ApiError::Unavailable(format!("tile renderer: {e}")))?
        .map_err(ApiError::Unavailable)?;
        if let Ok(mut m) = caches.blocks.lock() {
            for (&blk, v) in missing.iter().zip(&computed) {
                m.put(block_key(blk), v.clone());
            }
        }
        for (blk, v) in missing.into_iter().zip(computed) {
            blocks[usize::try_from(blk - b0).unwrap_or(0)] = Some(v);
        }
    }
    let h = TILE_HEIGHT_PX;
    for (c, col) in out
        .iter_mut()
        .enumerate()
        .take(usize::try_from(n_cols).unwrap_or(0))
    {
        let fa = f0 + c as u64 * g;
        let fb = (fa + g).min(f1);
        let mut levels = vec![0u8; h];
        for f in fa..fb {
            let blk = blocks[usize::try_from(f / BLOCK_FRAMES - b0).unwrap_or(0)]
                .as_deref()
                .unwrap_or(&[]);
            let at = usize::try_from(f % BLOCK_FRAMES).unwrap_or(0) * h;
            if let Some(frame) = blk.get(at..at + h) {
                for (m, &v) in levels.iter_mut().zip(frame) {
                    *m = (*m).max(v);
                }
            }
        }
        *col = Some(levels);
    }
    Ok(out)
}

/// For each image row (top = highest frequency), the bin range whose maximum it shows.
fn row_bins(lo: f64, hi: f64, fs: f64, fft_len: usize, n_bins: usize) -> Vec<(usize, usize)> {
    #[allow(clippy::cast_precision_loss)]
    let df = fs / fft_len as f64;
    #[allow(clippy::cast_precision_loss)]
    let dr = (hi - lo) / TILE_HEIGHT_PX as f64;
    (0..TILE_HEIGHT_PX)
        .map(|r| {
            #[allow(clippy::cast_precision_loss)]
            let top = hi - r as f64 * dr;
            let bottom = top - dr;
            // Bins with centre in [bottom, top); at least the nearest one.
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let k0 = (bottom / df).ceil().max(0.0) as usize;
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let k1 = ((top / df).ceil().max(0.0) as usize).min(n_bins);
            if k1 > k0 {
                (k0, k1)
            } else {
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let k = (((top + bottom) / 2.0 / df).round().max(0.0) as usize).min(n_bins - 1);
                (k, k + 1)
            }
        })
        .collect()
}

async fn render(
    blobs: &blob::BlobStore,
    caches: &TileCaches,
    s: TileSpec,
) -> Result<Bytes, ApiError> {
    let p = *s.stft.params();
    let rows = row_bins(s.lo_hz, s.hi_hz, s.fs, p.fft_len, s.stft.n_bins());
    let cols = columns(blobs, caches, &s, rows).await?;
    let lut = &LUTS[usize::from(s.cmap == ColorMap::Inferno)];
    let w = cols.len();
    let width = u32::try_from(w).unwrap_or(256);
    if cols.iter().all(Option::is_some) {
        // Every pixel is a level: an indexed PNG with the colour map as palette is a
        // quarter of the RGBA bytes to filter and compress.
        let mut idx = vec![0u8; w * TILE_HEIGHT_PX];
        for (c, col) in cols.iter().enumerate() {
            for (r, &q) in col.iter().flatten().enumerate() {
                idx[r * w + c] = q;
            }
        }
        return encode_png(&idx, width, Some(lut));
    }
    // The recording's last tile: transparent beyond its end.
    let mut rgba = vec![0u8; w * TILE_HEIGHT_PX * 4];
    for (c, col) in cols.iter().enumerate() {
        let Some(col) = col else { continue };
        for (r, &q) in col.iter().enumerate() {
            let i = (r * w + c) * 4;
            let q = usize::from(q);
            rgba[i..i + 3].copy_from_slice(&lut[3 * q..3 * q + 3]);
            rgba[i + 3] = 255;
        }
    }
    encode_png(&rgba, width, None)
}

/// A `w` × [`TILE_HEIGHT_PX`] PNG: 8-bit indices into `palette` (256 RGB entries,
/// opaque), or RGBA when `palette` is `None`.
fn encode_png(pixels: &[u8], w: u32, palette: Option<&[u8; 768]>) -> Result<Bytes, ApiError> {
    let mut out = Vec::with_capacity(pixels.len() / 2);
    {
        let mut enc = png::Encoder::new(&mut out, w, TILE_HEIGHT_PX as u32);
        match palette {
            Some(lut) => {
                enc.set_color(png::ColorType::Indexed);
                enc.set_palette(&lut[..]);
            }
            None => enc.set_color(png::ColorType::Rgba),
        }
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut wr = enc
            .write_header()
            .map_err(|e| ApiError::Unavailable(format!("png: {e}")))?;
        wr.write_image_data(pixels)
            .map_err(|e| ApiError::Unavailable(format!("png: {e}")))?;
    }
    Ok(Bytes::from(out))
}
