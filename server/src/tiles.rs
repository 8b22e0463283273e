//! Trips, spectrogram tiles and ABA traces (`docs/upload.md` documents the pyramid,
//! tile size, dB range and colour maps).
//!
//! * `GET /api/v1/trips/{trip}` — metadata, channels, warnings, tile geometry.
//! * `GET /api/v1/trips/{trip}/channels/{ch}/tiles/{z}/{x}.png?band=lo-hi&cmap=viridis`
//!   — a [`layout::TILE_WIDTH_PX`] × [`TILE_HEIGHT_PX`] PNG. At zoom `z` a pixel column
//!   is `2^(zmax − z)` STFT frames ([`StftParams::tiles`]: hop 256 samples), reduced by
//!   max over dB; from the stored pyramid when a column spans at least the channel's
//!   base (2 frames for new ingests), otherwise computed from the samples with the
//!   shared STFT (`crates/signal`).
//! * `GET /api/v1/trips/{trip}/channels/{ch}/trace?t0_s=&t1_s=&px=` — min/max envelope
//!   per point when zoomed out, raw samples when zoomed in, plus the position fixes
//!   (km, speed) of the same window.
//!
//! Tiles and traces are immutable for a recording: the strong ETag names the
//! recording's digest and every parameter; `If-None-Match` gives 304; responses carry
//! `Cache-Control: public, max-age=31536000, immutable`. Rendered tiles are kept in an
//! in-memory LRU (by bytes) and, for the default band only (a band is the client's
//! choice: persisting every one would let requests fill the disk), in the blob store
//! under `tiles/`.

use std::collections::HashMap;
use std::sync::{Arc, LazyLock, Mutex};

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use bundle::layout;
use bytes::Bytes;
use db::trips::{self, ChannelRecord, TripRecord};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use signal::{Stft, StftParams};
use utoipa::ToSchema;

use crate::{ApiError, AppState, ProblemItem};

/// Height of a tile, px (frequency rows).
pub const TILE_HEIGHT_PX: usize = 256;
/// Default upper band edge, Hz (the spec's 0–10 kHz, clipped to Nyquist).
pub const DEFAULT_BAND_HI_HZ: f64 = 10_000.0;
/// Renderer version: part of every ETag, bumped when the drawing changes.
const RENDER_VERSION: u32 = 2;
/// Most points a trace returns.
pub const MAX_TRACE_PX: u64 = 20_000;
/// Byte budget of the in-memory tile cache.
const CACHE_BYTES: usize = 64 << 20;
/// Byte budget of the fine-zoom frame blocks (a 10-minute 6-channel trip needs 72 MB).
const BLOCK_CACHE_BYTES: usize = 96 << 20;
/// Frames per block of per-frame row levels: one tile at one frame per pixel.
const BLOCK_FRAMES: u64 = layout::TILE_WIDTH_PX;
const _: () = assert!(
    BLOCK_FRAMES.is_multiple_of(2),
    "blocks must start on a frame pair"
);

fn bad(location: &str, reason: impl Into<String>) -> ApiError {
    let reason = reason.into();
    ApiError::BadRequest {
        detail: format!("{location}: {reason}"),
        errors: vec![ProblemItem {
            location: location.into(),
            reason,
        }],
    }
}

fn parse_pos<T: std::str::FromStr>(raw: &str, loc: &str) -> Result<T, ApiError> {
    raw.parse::<T>()
        .map_err(|_| bad(loc, format!("{raw:?} is not a valid number")))
}

/// A trip's row and channels, as the tile and trace handlers need them.
#[derive(Debug)]
struct TripMeta {
    trip: TripRecord,
    channels: Vec<ChannelRecord>,
}

/// Most trips whose metadata is kept in memory.
const META_TRIPS: usize = 1024;

/// The tile handlers' memory, one per [`AppState`]: trip metadata (a trip's rows never
/// change once committed, so a tile needs no query after the first), STFT plans per
/// sample rate, rendered tiles, and the fine-zoom frame blocks: the image-row levels of
/// every STFT frame of [`BLOCK_FRAMES`]-frame blocks, computed once and shared by all
/// fine zoom levels over them (a column at 2^k frames per pixel is the maximum of its
/// frames' levels), so zooming in on a region does not repeat its FFTs.
pub struct TileCaches {
    trips: Mutex<HashMap<i64, Arc<TripMeta>>>,
    plans: Mutex<HashMap<u64, Arc<Stft<f32>>>>,
    tiles: Mutex<TileCache>,
    blocks: Mutex<TileCache>,
}

impl Default for TileCaches {
    fn default() -> Self {
        Self {
            trips: Mutex::default(),
            plans: Mutex::default(),
            tiles: Mutex::new(TileCache::with_budget(CACHE_BYTES)),
            blocks: Mutex::new(TileCache::with_budget(BLOCK_CACHE_BYTES)),
        }
    }
}

impl std::fmt::Debug for TileCaches {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TileCaches").finish_non_exhaustive()
    }
}

impl TileCaches {
    /// The STFT plan of the tiles at `fs` (planning costs more than a tile's few frames).
    fn plan(&self, fs: f64) -> Result<Arc<Stft<f32>>, ApiError> {
        let mut m = self
            .plans
            .lock()
            .map_err(|_| ApiError::Unavailable("tile renderer: plan cache poisoned".into()))?;
        if let Some(p) = m.get(&fs.to_bits()) {
            return Ok(p.clone());
        }
        let p = Arc::new(
            Stft::<f32>::new(StftParams::tiles(fs))
                .map_err(|e| ApiError::Unavailable(format!("tile renderer: {e}")))?,
        );
        m.insert(fs.to_bits(), p.clone());
        Ok(p)
    }
}

async fn trip_meta(state: &AppState, trip_id: i64) -> Result<Arc<TripMeta>, ApiError> {
    let cached = state
        .tiles
        .trips
        .lock()
        .ok()
        .and_then(|m| m.get(&trip_id).cloned());
    if let Some(m) = cached {
        return Ok(m);
    }
    let trip = trips::get_trip(&state.pool, trip_id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("trip {trip_id}")))?;
    let channels = trips::trip_channels(&state.pool, trip_id).await?;
    let meta = Arc::new(TripMeta { trip, channels });
    if let Ok(mut m) = state.tiles.trips.lock() {
        if m.len() >= META_TRIPS {
            // Any entry: a miss costs two queries, not worth an LRU here.
            if let Some(k) = m.keys().next().copied() {
                m.remove(&k);
            }
        }
        m.insert(trip_id, meta.clone());
    }
    Ok(meta)
}

async fn trip_channel(
    state: &AppState,
    trip_raw: &str,
    ch_raw: &str,
) -> Result<(Arc<TripMeta>, ChannelRecord), ApiError> {
    let trip_id: i64 = parse_pos(trip_raw, "path.trip")?;
    let ch: i32 = parse_pos(ch_raw, "path.ch")?;
    let meta = trip_meta(state, trip_id).await?;
    let c = meta
        .channels
        .iter()
        .find(|c| c.idx == ch)
        .cloned()
        .ok_or_else(|| ApiError::not_found(format!("trip {trip_id} channel {ch}")))?;
    Ok((meta, c))
}

/// Tile geometry of a recording.
#[derive(Debug, Serialize, ToSchema)]
pub struct TileGeometry {
    pub tile_width_px: u64,
    pub tile_height_px: usize,
    /// Highest zoom level (one STFT frame per pixel).
    pub zmax: u32,
    pub stft_frames: u64,
    /// STFT hop, s (time between frame centres).
    pub hop_s: f64,
    /// Centre of frame 0, s after the first sample.
    pub first_frame_centre_s: f64,
    /// Seconds per pixel at z = 0 (halved at each zoom level).
    pub seconds_per_px_z0: f64,
    pub db_min: f64,
    pub db_max: f64,
}

/// A trip as clients see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct TripView {
    pub id: i64,
    pub bundle_id: i64,
    pub digest: String,
    pub vehicle: String,
    pub recorded_at: Option<chrono::DateTime<chrono::Utc>>,
    pub sample_rate_hz: i32,
    pub orientation: String,
    pub n_frames: i64,
    pub duration_s: f64,
    #[schema(value_type = Vec<Object>)]
    pub channels: Vec<ChannelRecord>,
    #[schema(value_type = Vec<Object>)]
    pub warnings: Value,
    /// Ground-truth defects of defects.csv: km, mm at this boundary.
    #[schema(value_type = Vec<Object>)]
    pub defects: Vec<Value>,
    pub tiles: TileGeometry,
}

/// Tile geometry of `n_samples` samples at `fs` Hz.
pub(crate) fn geometry(fs: f64, n_samples: u64) -> TileGeometry {
    let p = StftParams::tiles(fs);
    let nf = StftParams::tiles(1.0).n_frames(n_samples);
    let zmax = layout::zmax(nf);
    #[allow(clippy::cast_precision_loss)]
    let spp0 = (1u64 << zmax) as f64 * p.hop as f64 / fs;
    #[allow(clippy::cast_precision_loss)]
    TileGeometry {
        tile_width_px: layout::TILE_WIDTH_PX,
        tile_height_px: TILE_HEIGHT_PX,
        zmax,
        stft_frames: nf,
        hop_s: p.hop as f64 / fs,
        first_frame_centre_s: p.window_len as f64 / 2.0 / fs,
        seconds_per_px_z0: spp0,
        db_min: layout::DB_MIN,
        db_max: layout::DB_MAX,
    }
}

/// A trip's metadata, channels, warnings, defects and tile geometry.
#[utoipa::path(get, path = "/api/v1/trips/{trip}", params(("trip" = i64, Path, minimum = 1, maximum = 9.0e18)), responses(
    (status = 200, body = TripView),
    (status = 404, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_trip(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<TripView>, ApiError> {
    let id: i64 = parse_pos(&raw, "path.trip")?;
    let t = trips::get_trip(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("trip {id}")))?;
    let channels = trips::trip_channels(&state.pool, id).await?;
    let defects = trips::trip_defects(&state.pool, id)
        .await?
        .into_iter()
        .map(|d| {
            serde_json::json!({
                "id": d.defect_id, "line": d.line, "km": d.chainage_m / 1000.0,
                "rail": d.rail, "kind": d.kind, "severity": d.severity,
                "depth_mm": d.depth_m.map(|v| v * 1000.0),
                "length_mm": d.length_m.map(|v| v * 1000.0),
                "width_mm": d.width_m.map(|v| v * 1000.0),
            })
        })
        .collect();
    Ok(Json(TripView {
        id: t.id,
        bundle_id: t.bundle_id,
        digest: t.digest.clone(),
        vehicle: t.vehicle.clone(),
        recorded_at: t.recorded_at,
        sample_rate_hz: t.sample_rate_hz,
        orientation: t.orientation.clone(),
        n_frames: t.n_frames,
        duration_s: t.duration_s,
        channels,
        warnings: t.warnings.clone(),
        defects,
        tiles: geometry(
            f64::from(t.sample_rate_hz),
            u64::try_from(t.n_frames).unwrap_or(0),
        ),
    }))
}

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

fn etag_of(digest: &str, parts: &str) -> String {
    format!(
        "\"{}-{parts}-r{RENDER_VERSION}\"",
        &digest[..digest.len().min(20)]
    )
}

fn not_modified(headers: &HeaderMap, etag: &str) -> bool {
    headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"))
}

fn immutable(mut r: Response, etag: &str) -> Response {
    let h = r.headers_mut();
    if let Ok(v) = HeaderValue::from_str(etag) {
        h.insert(header::ETAG, v);
    }
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("public, max-age=31536000, immutable"),
    );
    r
}

/// In-memory LRU of byte blobs (rendered tiles, frame blocks), bounded by bytes.
struct TileCache {
    map: HashMap<String, (Bytes, u64)>,
    budget: usize,
    bytes: usize,
    tick: u64,
}

impl TileCache {
    fn with_budget(budget: usize) -> Self {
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

/// One spectrogram tile as PNG.
#[utoipa::path(get, path = "/api/v1/trips/{trip}/channels/{ch}/tiles/{z}/{x}.png",
    params(("trip" = i64, Path, minimum = 1, maximum = 9.0e18), ("ch" = i32, Path, minimum = 0, maximum = 63), ("z" = u32, Path, minimum = 0, maximum = 63), ("x" = String, Path, description = "tile index then .png", pattern = r"^[0-9]{1,19}\.png$"),
           ("band" = Option<String>, Query, description = "lo-hi Hz, 0 <= lo < hi <= Nyquist", pattern = r"^[0-9]{1,6}(\.[0-9]{1,6})?-[0-9]{1,6}(\.[0-9]{1,6})?$"),
           ("cmap" = Option<String>, Query, description = "viridis or inferno", pattern = "^(viridis|inferno)$")),
    responses((status = 200, content_type = "image/png"), (status = 304),
              (status = 400, body = crate::Problem, content_type = "application/problem+json", description = "the query string does not parse (a `cmap` not in the list, a repeated key)"),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn tile(
    State(state): State<AppState>,
    Path((trip_raw, ch_raw, z_raw, x_raw)): Path<(String, String, String, String)>,
    Query(q): Query<TileQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (meta, c) = trip_channel(&state, &trip_raw, &ch_raw).await?;
    let rec = RecordedChannel::of_trip(&meta.trip, &c);
    tile_of(&state, &rec, &z_raw, &x_raw, &q, &headers).await
}

/// One channel of samples in the recording-store layout (`docs/recording-store.md`)
/// that tiles and traces are drawn from: a trip's channel, or a simulation's ABA.
#[derive(Debug, Clone)]
pub(crate) struct RecordedChannel {
    /// Content identity of the samples: ETags and stored tiles are keyed by it.
    pub digest: String,
    /// Recording-store prefix.
    pub prefix: String,
    pub ch: usize,
    pub sample_rate_hz: f64,
    pub n_samples: u64,
    /// Levels of the stored spectrogram pyramid (0: tiles are computed from the
    /// samples at every zoom).
    pub spectro_levels: u32,
    /// Frames per row of the pyramid's level 0.
    pub spectro_base_frames: u64,
    pub envelope_levels: u32,
}

impl RecordedChannel {
    fn of_trip(t: &TripRecord, c: &ChannelRecord) -> Self {
        Self {
            digest: t.digest.clone(),
            prefix: t.blob_prefix.clone(),
            ch: usize::try_from(c.idx).unwrap_or(0),
            sample_rate_hz: f64::from(t.sample_rate_hz),
            n_samples: u64::try_from(t.n_frames).unwrap_or(0),
            spectro_levels: u32::try_from(c.spectro_levels).unwrap_or(0),
            spectro_base_frames: u64::try_from(c.spectro_base_frames).unwrap_or(0),
            envelope_levels: u32::try_from(c.envelope_levels).unwrap_or(0),
        }
    }

    #[allow(clippy::cast_precision_loss)]
    fn duration_s(&self) -> f64 {
        self.n_samples as f64 / self.sample_rate_hz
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

/// Trace query.
#[derive(Debug, Deserialize)]
pub struct TraceQuery {
    pub t0_s: Option<String>,
    pub t1_s: Option<String>,
    pub px: Option<String>,
}

/// A position fix at the JSON boundary.
#[derive(Debug, Serialize, ToSchema)]
pub struct FixView {
    pub t_s: f64,
    pub line: String,
    pub km: f64,
    pub speed_kmh: f64,
}

/// An ABA trace window.
#[derive(Debug, Serialize, ToSchema)]
pub struct TraceView {
    pub t0_s: f64,
    pub t1_s: f64,
    /// First sample index of the window.
    pub first_sample: u64,
    /// 0: `samples` holds raw samples; L >= 1: `min`/`max` per envelope entry of 16^L samples.
    pub level: u32,
    /// Time of the first point (sample or entry start), s.
    pub first_t_s: f64,
    /// Time between points, s.
    pub step_s: f64,
    /// Raw samples, m/s² (level 0).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub samples: Vec<f32>,
    /// Envelope minima, m/s² (level >= 1).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub min: Vec<f32>,
    /// Envelope maxima, m/s² (level >= 1).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub max: Vec<f32>,
    /// Position fixes covering the window (one either side included).
    pub position: Vec<FixView>,
}

/// The ABA trace of a window, with km and speed.
#[utoipa::path(get, path = "/api/v1/trips/{trip}/channels/{ch}/trace",
    params(("trip" = i64, Path, minimum = 1, maximum = 9.0e18), ("ch" = i32, Path, minimum = 0, maximum = 63), ("t0_s" = f64, Query, minimum = 0), ("t1_s" = f64, Query, minimum = 0), ("px" = u64, Query, minimum = 1, maximum = 20000)),
    responses((status = 200, body = TraceView), (status = 304),
              (status = 400, body = crate::Problem, content_type = "application/problem+json", description = "the query string does not parse (a repeated key)"),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn trace(
    State(state): State<AppState>,
    Path((trip_raw, ch_raw)): Path<(String, String)>,
    Query(q): Query<TraceQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (meta, c) = trip_channel(&state, &trip_raw, &ch_raw).await?;
    let rec = RecordedChannel::of_trip(&meta.trip, &c);
    trace_of(
        &state,
        &rec,
        &q,
        &headers,
        TracePositions::Trip(meta.trip.id),
    )
    .await
}

/// Where a trace's position fixes come from.
#[derive(Debug, Clone)]
pub(crate) enum TracePositions {
    /// A trip's position fixes.
    Trip(i64),
    /// A simulated passage: at `start_m` on the track at t = 0, at `speed_m_s`; its
    /// fixes are the window's ends, on the line `line`.
    Passage {
        line: &'static str,
        start_m: f64,
        speed_m_s: f64,
    },
}

/// The trace of a window of `rec`, with the position fixes `positions` gives.
pub(crate) async fn trace_of(
    state: &AppState,
    rec: &RecordedChannel,
    q: &TraceQuery,
    headers: &HeaderMap,
    positions: TracePositions,
) -> Result<Response, ApiError> {
    let mut errors = Vec::new();
    let mut num = |raw: &Option<String>, loc: &str| -> Option<f64> {
        match raw.as_deref().map(str::parse::<f64>) {
            Some(Ok(v)) if v.is_finite() => Some(v),
            _ => {
                errors.push(ProblemItem {
                    location: format!("query.{loc}"),
                    reason: "required finite number".into(),
                });
                None
            }
        }
    };
    let t0 = num(&q.t0_s, "t0_s");
    let t1 = num(&q.t1_s, "t1_s");
    let px = num(&q.px, "px");
    let (Some(t0), Some(t1), Some(px)) = (t0, t1, px) else {
        return Err(ApiError::BadRequest {
            detail: "invalid trace parameters".into(),
            errors,
        });
    };
    #[allow(clippy::cast_precision_loss)]
    let max_px = MAX_TRACE_PX as f64;
    let duration_s = rec.duration_s();
    if !(t1 > t0 && t0 >= 0.0 && t0 < duration_s) {
        return Err(bad(
            "query.t1_s",
            format!("need 0 <= t0_s < duration {duration_s} s and t1_s > t0_s"),
        ));
    }
    if !(1.0..=max_px).contains(&px) || px.fract() != 0.0 {
        return Err(bad("query.px", format!("an integer in 1..={MAX_TRACE_PX}")));
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let px = px as u64;
    let etag = etag_of(&rec.digest, &format!("c{}-trace-{t0}-{t1}-{px}", rec.ch));
    if not_modified(headers, &etag) {
        return Ok(immutable(StatusCode::NOT_MODIFIED.into_response(), &etag));
    }
    let fs = rec.sample_rate_hz;
    let n = rec.n_samples;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let a = ((t0 * fs).floor() as u64).min(n);
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let b = ((t1 * fs).ceil() as u64).min(n).max(a + 1).min(n);
    let count = b - a;
    let level = bundle::store::level_for_window(count, px).min(rec.envelope_levels);
    let ch = rec.ch;
    let mut view = TraceView {
        t0_s: t0,
        t1_s: t1,
        first_sample: a,
        level,
        first_t_s: 0.0,
        step_s: 0.0,
        samples: vec![],
        min: vec![],
        max: vec![],
        position: vec![],
    };
    let store_err =
        |e: bundle::store::StoreError| ApiError::Unavailable(format!("recording store: {e}"));
    if level == 0 {
        let raw = state
            .blobs
            .get_range_uncached(&layout::sample_key(&rec.prefix, ch), a * 4..b * 4)
            .await?;
        view.samples = bundle::store::read_samples(&raw, 0, count).map_err(store_err)?;
        #[allow(clippy::cast_precision_loss)]
        {
            view.first_t_s = a as f64 / fs;
        }
        view.step_s = 1.0 / fs;
    } else {
        let (e0, ne) = bundle::store::entries_covering(a, count, level);
        let len = bundle::store::level_len(n, level);
        let ne = ne.min(len - e0);
        let raw = state
            .blobs
            .get_range_uncached(
                &layout::envelope_key(&rec.prefix, ch, level),
                e0 * 8..(e0 + ne) * 8,
            )
            .await?;
        let entries = bundle::store::read_envelope(&raw, 0, ne).map_err(store_err)?;
        let per = bundle::store::samples_per_entry(level);
        #[allow(clippy::cast_precision_loss)]
        {
            view.first_t_s = (e0 * per) as f64 / fs;
            view.step_s = per as f64 / fs;
        }
        view.min = entries.iter().map(|m| m.min).collect();
        view.max = entries.iter().map(|m| m.max).collect();
    }
    view.position = match positions {
        TracePositions::Trip(trip_id) => trips::trip_positions(&state.pool, trip_id, t0, t1)
            .await?
            .into_iter()
            .map(|p| FixView {
                t_s: p.t_s,
                line: p.line,
                km: p.chainage_m / 1000.0,
                speed_kmh: p.speed_m_s * 3.6,
            })
            .collect(),
        TracePositions::Passage {
            line,
            start_m,
            speed_m_s,
        } => [t0, t1.min(duration_s)]
            .into_iter()
            .map(|t_s| FixView {
                t_s,
                line: line.into(),
                km: (start_m + speed_m_s * t_s) / 1000.0,
                speed_kmh: speed_m_s * 3.6,
            })
            .collect(),
    };
    Ok(immutable(Json(view).into_response(), &etag))
}
