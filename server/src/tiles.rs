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
//!
//! `trip`: the trip view and the trip channel handlers; `render`: tiles, drawn from
//! any [`RecordedChannel`], and their caches; `trace`: traces and their position fixes.

mod render;
mod trace;
mod trip;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::Response;
use bundle::layout;
use serde::Serialize;
use signal::{Stft, StftParams};
use utoipa::ToSchema;

use crate::{ApiError, ProblemItem};
use render::TileCache;
use trip::TripMeta;

pub(crate) use render::{TileQuery, tile_of};
pub(crate) use trace::{FixView, TracePositions, TraceQuery, TraceView, trace_of};
pub(crate) use trip::{__path_get_trip, __path_tile, __path_trace};
pub use trip::{TripView, get_trip, tile, trace};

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
    #[allow(clippy::cast_precision_loss)]
    fn duration_s(&self) -> f64 {
        self.n_samples as f64 / self.sample_rate_hz
    }
}
