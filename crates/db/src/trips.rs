//! Accepted trips with their channels, position fixes and ground-truth defects
//! (`migrations/0002_trips.sql`); uploads are [`crate::uploads`], bundles
//! [`crate::bundles`].
//!
//! Quantities are SI (m, m/s); the HTTP layer converts to km and km/h at its boundary.

use chrono::{DateTime, Utc};
use serde_json::Value;
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;

/// The trip with this content digest, if any.
pub async fn trip_by_digest(
    conn: impl PgExecutor<'_>,
    digest: &str,
) -> Result<Option<i64>, DbError> {
    let row: Option<(i64,)> = sqlx::query_as("SELECT id FROM trip WHERE digest = $1")
        .bind(digest)
        .fetch_optional(conn)
        .await?;
    Ok(row.map(|(i,)| i))
}

/// Whether a trip's recording lives under `prefix` (its provisional prefix committed).
pub async fn prefix_in_use(conn: impl PgExecutor<'_>, prefix: &str) -> Result<bool, DbError> {
    let (used,): (bool,) =
        sqlx::query_as("SELECT EXISTS (SELECT 1 FROM trip WHERE blob_prefix = $1)")
            .bind(prefix)
            .fetch_one(conn)
            .await?;
    Ok(used)
}

/// A channel row of a new trip.
#[derive(Debug, Clone)]
pub struct NewChannel {
    pub name: String,
    pub axle: i32,
    pub side: String,
    pub axis: String,
    pub offset_m: f64,
    pub scale: f64,
    pub envelope_levels: i32,
    pub spectro_levels: i32,
    /// Frames per row of spectrogram level 0 (`bundle::layout`).
    pub spectro_base_frames: i32,
}

/// A position fix, SI.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, serde::Serialize)]
pub struct PositionRow {
    pub t_s: f64,
    pub line: String,
    pub chainage_m: f64,
    pub speed_m_s: f64,
    pub track: Option<String>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
}

/// A ground-truth defect, SI.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, serde::Serialize)]
pub struct DefectRow {
    pub defect_id: String,
    pub line: String,
    pub chainage_m: f64,
    pub rail: String,
    pub kind: String,
    pub severity: Option<String>,
    pub depth_m: Option<f64>,
    pub length_m: Option<f64>,
    pub width_m: Option<f64>,
}

/// The wire name of a `bundle` enum (its serde name, e.g. `insulated_joint`), as stored.
pub fn wire_name<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

impl From<&bundle::Fix> for PositionRow {
    fn from(f: &bundle::Fix) -> Self {
        Self {
            t_s: f.t_s,
            line: f.line.clone(),
            chainage_m: f.chainage_m,
            speed_m_s: f.speed_m_s,
            track: f.track.clone(),
            lat_deg: f.lat_deg,
            lon_deg: f.lon_deg,
        }
    }
}

impl From<&bundle::Defect> for DefectRow {
    fn from(d: &bundle::Defect) -> Self {
        Self {
            defect_id: d.id.clone(),
            line: d.line.clone(),
            chainage_m: d.chainage_m,
            rail: wire_name(&d.rail),
            kind: wire_name(&d.kind),
            severity: d.severity.as_ref().map(wire_name),
            depth_m: d.depth_m,
            length_m: d.length_m,
            width_m: d.width_m,
        }
    }
}

/// Everything a new trip is made of.
#[derive(Debug, Clone)]
pub struct NewTrip {
    pub digest: String,
    pub bundle_id: i64,
    pub vehicle: String,
    pub recorded_at: Option<DateTime<Utc>>,
    pub sample_rate_hz: i32,
    pub orientation: String,
    pub n_frames: i64,
    pub duration_s: f64,
    pub blob_prefix: String,
    pub trip_json: Value,
    pub warnings: Value,
    pub file_sha256: Value,
    pub channels: Vec<NewChannel>,
    pub positions: Vec<PositionRow>,
    pub defects: Vec<DefectRow>,
}

/// Inserts a trip with its channels, fixes and defects. `None` when a trip with
/// the same digest exists (nothing is written then).
pub async fn insert_trip(tx: &mut PgConnection, t: &NewTrip) -> Result<Option<i64>, DbError> {
    let row: Option<(i64,)> = sqlx::query_as(
        "INSERT INTO trip (digest, bundle_id, vehicle, recorded_at, sample_rate_hz, orientation,
                           n_frames, duration_s, blob_prefix, trip_json, warnings, file_sha256)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)
         ON CONFLICT (digest) DO NOTHING
         RETURNING id",
    )
    .bind(&t.digest)
    .bind(t.bundle_id)
    .bind(&t.vehicle)
    .bind(t.recorded_at)
    .bind(t.sample_rate_hz)
    .bind(&t.orientation)
    .bind(t.n_frames)
    .bind(t.duration_s)
    .bind(&t.blob_prefix)
    .bind(&*crate::storable_json(&t.trip_json))
    .bind(&*crate::storable_json(&t.warnings))
    .bind(&t.file_sha256)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((trip_id,)) = row else {
        return Ok(None);
    };
    for (i, c) in t.channels.iter().enumerate() {
        sqlx::query(
            "INSERT INTO trip_channel (trip_id, idx, name, axle, side, axis, offset_m, scale,
                                       envelope_levels, spectro_levels, spectro_base_frames)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
        )
        .bind(trip_id)
        .bind(i32::try_from(i).unwrap_or(i32::MAX))
        .bind(&c.name)
        .bind(c.axle)
        .bind(&c.side)
        .bind(&c.axis)
        .bind(c.offset_m)
        .bind(c.scale)
        .bind(c.envelope_levels)
        .bind(c.spectro_levels)
        .bind(c.spectro_base_frames)
        .execute(&mut *tx)
        .await?;
    }
    // Fixes in bulk: one UNNEST per 10 000 rows keeps statements small.
    for (chunk_no, chunk) in t.positions.chunks(10_000).enumerate() {
        let base = chunk_no * 10_000;
        let seq: Vec<i32> = (0..chunk.len())
            .map(|i| i32::try_from(base + i).unwrap_or(i32::MAX))
            .collect();
        let col = |f: fn(&PositionRow) -> f64| chunk.iter().map(f).collect::<Vec<f64>>();
        sqlx::query(
            "INSERT INTO trip_position (trip_id, seq, t_s, line, chainage_m, speed_m_s, track,
                                        lat_deg, lon_deg)
             SELECT $1, * FROM unnest($2::int[], $3::float8[], $4::text[], $5::float8[],
                                      $6::float8[], $7::text[], $8::float8[], $9::float8[])",
        )
        .bind(trip_id)
        .bind(&seq)
        .bind(col(|p| p.t_s))
        .bind(chunk.iter().map(|p| p.line.clone()).collect::<Vec<_>>())
        .bind(col(|p| p.chainage_m))
        .bind(col(|p| p.speed_m_s))
        .bind(chunk.iter().map(|p| p.track.clone()).collect::<Vec<_>>())
        .bind(chunk.iter().map(|p| p.lat_deg).collect::<Vec<_>>())
        .bind(chunk.iter().map(|p| p.lon_deg).collect::<Vec<_>>())
        .execute(&mut *tx)
        .await?;
    }
    for d in &t.defects {
        sqlx::query(
            "INSERT INTO trip_defect (trip_id, defect_id, line, chainage_m, rail, kind, severity,
                                      depth_m, length_m, width_m)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(trip_id)
        .bind(&d.defect_id)
        .bind(&d.line)
        .bind(d.chainage_m)
        .bind(&d.rail)
        .bind(&d.kind)
        .bind(&d.severity)
        .bind(d.depth_m)
        .bind(d.length_m)
        .bind(d.width_m)
        .execute(&mut *tx)
        .await?;
    }
    Ok(Some(trip_id))
}

/// A trip as stored.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct TripRecord {
    pub id: i64,
    pub digest: String,
    pub bundle_id: i64,
    pub vehicle: String,
    pub recorded_at: Option<DateTime<Utc>>,
    pub sample_rate_hz: i32,
    pub orientation: String,
    pub n_frames: i64,
    pub duration_s: f64,
    pub blob_prefix: String,
    pub trip_json: Value,
    pub warnings: Value,
    pub created_at: DateTime<Utc>,
}

#[derive(Debug, Clone, sqlx::FromRow, serde::Serialize)]
pub struct ChannelRecord {
    pub idx: i32,
    pub name: String,
    pub axle: i32,
    pub side: String,
    pub axis: String,
    pub offset_m: f64,
    pub scale: f64,
    pub envelope_levels: i32,
    pub spectro_levels: i32,
    /// Frames per row of spectrogram level 0 (`bundle::layout`).
    pub spectro_base_frames: i32,
}

pub async fn get_trip(conn: impl PgExecutor<'_>, id: i64) -> Result<Option<TripRecord>, DbError> {
    Ok(sqlx::query_as::<_, TripRecord>(
        "SELECT id, digest, bundle_id, vehicle, recorded_at, sample_rate_hz, orientation,
                n_frames, duration_s, blob_prefix, trip_json, warnings, created_at
           FROM trip WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(conn)
    .await?)
}

pub async fn trip_channels(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
) -> Result<Vec<ChannelRecord>, DbError> {
    Ok(sqlx::query_as::<_, ChannelRecord>(
        "SELECT idx, name, axle, side, axis, offset_m, scale, envelope_levels, spectro_levels,
                spectro_base_frames
           FROM trip_channel WHERE trip_id = $1 ORDER BY idx",
    )
    .bind(trip_id)
    .fetch_all(conn)
    .await?)
}

/// Fixes with `t0_s <= t_s <= t1_s`, plus the nearest one on each side (so a
/// window between two fixes can still be interpolated).
pub async fn trip_positions(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
    t0_s: f64,
    t1_s: f64,
) -> Result<Vec<PositionRow>, DbError> {
    Ok(sqlx::query_as::<_, PositionRow>(
        "WITH w AS (
            SELECT coalesce((SELECT max(seq) FROM trip_position
                              WHERE trip_id = $1 AND t_s < $2), 0) AS lo,
                   coalesce((SELECT min(seq) FROM trip_position
                              WHERE trip_id = $1 AND t_s > $3), 2147483647) AS hi)
         SELECT t_s, line, chainage_m, speed_m_s, track, lat_deg, lon_deg
           FROM trip_position, w
          WHERE trip_id = $1 AND seq BETWEEN w.lo AND w.hi
          ORDER BY seq",
    )
    .bind(trip_id)
    .bind(t0_s)
    .bind(t1_s)
    .fetch_all(conn)
    .await?)
}

pub async fn trip_defects(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
) -> Result<Vec<DefectRow>, DbError> {
    Ok(sqlx::query_as::<_, DefectRow>(
        "SELECT defect_id, line, chainage_m, rail, kind, severity, depth_m, length_m, width_m
           FROM trip_defect WHERE trip_id = $1 ORDER BY defect_id",
    )
    .bind(trip_id)
    .fetch_all(conn)
    .await?)
}

/// Whether the trip's bundle held a `defects.csv` (complete ground truth: every
/// candidate away from its rows is plain track), even one without rows.
pub async fn has_defects_file(conn: impl PgExecutor<'_>, trip_id: i64) -> Result<bool, DbError> {
    let row: Option<(bool,)> = sqlx::query_as(
        "SELECT EXISTS (SELECT 1 FROM jsonb_array_elements(file_sha256) f
                         WHERE f ->> 0 = 'defects.csv')
           FROM trip WHERE id = $1",
    )
    .bind(trip_id)
    .fetch_optional(conn)
    .await?;
    Ok(row.is_some_and(|(b,)| b))
}

/// Number of trips (tests and metrics).
pub async fn count_trips(conn: impl PgExecutor<'_>) -> Result<i64, DbError> {
    let (n,): (i64,) = sqlx::query_as("SELECT count(*) FROM trip")
        .fetch_one(conn)
        .await?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows carry the values of the CSV text (the spec's example rows), in SI.
    #[test]
    fn rows_from_parsed_bundle_files() {
        let mut w = Vec::new();
        let csv = "id,line,km,rail,kind,severity,depth_mm,length_mm,width_mm\n\
                   A,5510,12.8031,right,squat,severe,1.1,48,40\n\
                   J1,5510,13.5000,left,insulated_joint,,,,\n";
        let d: Vec<DefectRow> = bundle::parse_defects(csv.as_bytes(), &mut w)
            .expect("spec example parses")
            .iter()
            .map(DefectRow::from)
            .collect();
        let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-9);
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].defect_id.as_str(), d[0].line.as_str()), ("A", "5510"));
        assert!((d[0].chainage_m - 12_803.1).abs() < 1e-6);
        assert_eq!((d[0].rail.as_str(), d[0].kind.as_str()), ("right", "squat"));
        assert_eq!(d[0].severity.as_deref(), Some("severe"));
        assert!(close(d[0].depth_m, 0.0011) && close(d[0].length_m, 0.048));
        assert!(close(d[0].width_m, 0.040));
        assert_eq!(
            (d[1].rail.as_str(), d[1].kind.as_str()),
            ("left", "insulated_joint")
        );
        assert_eq!((d[1].severity.clone(), d[1].depth_m), (None, None));

        let pos = "t_s,line,km,speed_kmh,track,lat,lon\n0.000,5510,12.3450,79.2,1,48.1612,11.5263\n\
                   0.100,5510,12.3472,79.2,,,\n";
        let p: Vec<PositionRow> = bundle::parse_positions(pos.as_bytes(), &mut w)
            .expect("spec example parses")
            .iter()
            .map(PositionRow::from)
            .collect();
        assert_eq!(p.len(), 2);
        assert!((p[0].chainage_m - 12_345.0).abs() < 1e-6 && (p[1].t_s - 0.1).abs() < 1e-12);
        assert!((p[0].speed_m_s - 22.0).abs() < 1e-9, "79.2 km/h = 22 m/s");
        assert_eq!(
            (p[0].track.as_deref(), p[1].track.as_deref()),
            (Some("1"), None)
        );
        assert!(close(p[0].lat_deg, 48.1612) && close(p[0].lon_deg, 11.5263));
        assert_eq!((p[1].lat_deg, p[1].line.as_str()), (None, "5510"));
    }
}
