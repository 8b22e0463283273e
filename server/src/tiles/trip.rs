//! Trips as clients see them, and the tile and trace routes of a trip's channels (thin
//! wrappers of [`super::tile_of`] and [`super::trace_of`]).

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::Response;
use db::trips::{self, ChannelRecord, TripRecord};
use serde::Serialize;
use serde_json::Value;
use utoipa::ToSchema;

use super::{
    RecordedChannel, TileGeometry, TileQuery, TracePositions, TraceQuery, TraceView, geometry,
    parse_pos, tile_of, trace_of,
};
use crate::{ApiError, AppState};

/// A trip's row and channels, as the tile and trace handlers need them.
#[derive(Debug)]
pub(super) struct TripMeta {
    trip: TripRecord,
    channels: Vec<ChannelRecord>,
}

/// Most trips whose metadata is kept in memory.
const META_TRIPS: usize = 1024;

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

impl RecordedChannel {
    pub(super) fn of_trip(t: &TripRecord, c: &ChannelRecord) -> Self {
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
}
