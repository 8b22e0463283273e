//! The trip catalogue: what the browser and the CLI list (read side only; the ingest
//! writes trips in [`crate::trips`]).

use chrono::{DateTime, Utc};
use sqlx::PgExecutor;

use crate::DbError;

/// One trip in a listing.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct TripSummary {
    /// Trip id.
    pub id: i64,
    /// Vehicle.
    pub vehicle: String,
    /// `recorded_at` of trip.json.
    pub recorded_at: Option<DateTime<Utc>>,
    /// `forward` or `reverse`.
    pub orientation: String,
    /// Recording length, s.
    pub duration_s: f64,
    /// Channels.
    pub n_channels: i64,
    /// Line of the first position fix.
    pub line: Option<String>,
    /// Chainage of the first fix, m.
    pub first_chainage_m: Option<f64>,
    /// Chainage of the last fix, m.
    pub last_chainage_m: Option<f64>,
    /// Ground-truth defects registered with the trip.
    pub n_defects: i64,
    /// Warnings stored with the trip.
    pub n_warnings: i64,
}

/// Trips, newest first (by id), at most `limit`, with ids below
/// `before_id` when given (keyset pagination).
pub async fn list_trips(
    conn: impl PgExecutor<'_>,
    limit: i64,
    before_id: Option<i64>,
) -> Result<Vec<TripSummary>, DbError> {
    Ok(sqlx::query_as::<_, TripSummary>(
        "SELECT t.id, t.vehicle, t.recorded_at, t.orientation, t.duration_s,
                (SELECT count(*) FROM trip_channel c WHERE c.trip_id = t.id) AS n_channels,
                f.line, f.chainage_m AS first_chainage_m, l.chainage_m AS last_chainage_m,
                (SELECT count(*) FROM trip_defect d WHERE d.trip_id = t.id) AS n_defects,
                jsonb_array_length(t.warnings)::bigint AS n_warnings
           FROM trip t
           LEFT JOIN LATERAL (SELECT line, chainage_m FROM trip_position p
                               WHERE p.trip_id = t.id ORDER BY seq LIMIT 1) f ON true
           LEFT JOIN LATERAL (SELECT chainage_m FROM trip_position p
                               WHERE p.trip_id = t.id ORDER BY seq DESC LIMIT 1) l ON true
          WHERE $2::bigint IS NULL OR t.id < $2
          ORDER BY t.id DESC
          LIMIT $1",
    )
    .bind(limit)
    .bind(before_id)
    .fetch_all(conn)
    .await?)
}
