//! Defect sites (`migrations/0009_sites.sql`): their rows, a processed trip's passes
//! over them, their aggregates, verdicts, and the squat map's query.
//!
//! A trip's detections are assigned to sites in its processing's completion
//! transaction (the assignment itself is `detect::sites`, pure), under a lock per line
//! so that two trips of one line never form the same site twice:
//! [`lock_lines`], [`near`], [`create`], then `detections::replace`, then [`refresh`]:
//! the trip's extent and passes (a site it ran over without a detection counts as a
//! pass), the passes of earlier trips over sites it created, and the aggregates of
//! every site it touched. A site left without detections and without a verdict is
//! deleted.

use bundle::Severity;
use chrono::{DateTime, Utc};
use serde::Serialize;
use sqlx::{PgConnection, PgExecutor};

use crate::DbError;

/// A site as the assignment sees it.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct SitePlace {
    pub id: i64,
    pub line: String,
    pub rail: String,
    pub chainage_m: f64,
}

/// Serialises the site changes of trips on these lines (sorted, so two commits never
/// wait for each other in opposite orders).
pub async fn lock_lines(tx: &mut PgConnection, lines: &[String]) -> Result<(), DbError> {
    let mut lines = lines.to_vec();
    lines.sort();
    lines.dedup();
    for l in &lines {
        sqlx::query("SELECT pg_advisory_xact_lock(hashtextextended('defect_site:' || $1, 0))")
            .bind(l)
            .execute(&mut *tx)
            .await?;
    }
    Ok(())
}

/// Sites of `line` with `from_m <= chainage <= to_m`.
pub async fn near(
    conn: impl PgExecutor<'_>,
    line: &str,
    from_m: f64,
    to_m: f64,
) -> Result<Vec<SitePlace>, DbError> {
    Ok(sqlx::query_as::<_, SitePlace>(
        "SELECT id, line, rail, chainage_m FROM defect_site
          WHERE line = $1 AND chainage_m BETWEEN $2 AND $3",
    )
    .bind(line)
    .bind(from_m)
    .bind(to_m)
    .fetch_all(conn)
    .await?)
}

/// A site to create: where, and the kind its first detection was called.
#[derive(Debug, Clone, PartialEq)]
pub struct NewSite {
    pub line: String,
    pub rail: String,
    pub chainage_m: f64,
    pub kind: String,
}

/// Creates sites; returns their ids in order.
pub async fn create(tx: &mut PgConnection, sites: &[NewSite]) -> Result<Vec<i64>, DbError> {
    if sites.is_empty() {
        return Ok(Vec::new());
    }
    let rows: Vec<(i64,)> = sqlx::query_as(
        "INSERT INTO defect_site (line, rail, chainage_m, kind)
         SELECT n.line, n.rail, n.chainage_m, n.kind
           FROM unnest($1::text[], $2::text[], $3::float8[], $4::text[])
             WITH ORDINALITY AS n(line, rail, chainage_m, kind, o)
          ORDER BY o
         RETURNING id",
    )
    .bind(sites.iter().map(|s| s.line.clone()).collect::<Vec<_>>())
    .bind(sites.iter().map(|s| s.rail.clone()).collect::<Vec<_>>())
    .bind(sites.iter().map(|s| s.chainage_m).collect::<Vec<_>>())
    .bind(sites.iter().map(|s| s.kind.clone()).collect::<Vec<_>>())
    .fetch_all(&mut *tx)
    .await?;
    Ok(rows.into_iter().map(|(i,)| i).collect())
}

/// The lines trip `trip_id` ran on, and those of the sites `touched`.
pub async fn lines_of(
    conn: impl PgExecutor<'_>,
    trip_id: i64,
    touched: &[i64],
) -> Result<Vec<String>, DbError> {
    let rows: Vec<(String,)> = sqlx::query_as(
        "SELECT DISTINCT line FROM trip_position WHERE trip_id = $1
         UNION SELECT line FROM defect_site WHERE id = ANY($2)",
    )
    .bind(trip_id)
    .bind(touched)
    .fetch_all(conn)
    .await?;
    Ok(rows.into_iter().map(|(l,)| l).collect())
}

/// The sites of trip `trip_id`'s current detections and passes (before a replacement:
/// the sites it will have to refresh).
pub async fn touched_by(conn: impl PgExecutor<'_>, trip_id: i64) -> Result<Vec<i64>, DbError> {
    let rows: Vec<(i64,)> = sqlx::query_as(
        "SELECT site_id FROM site_pass WHERE trip_id = $1
         UNION SELECT site_id FROM trip_detection WHERE trip_id = $1 AND site_id IS NOT NULL",
    )
    .bind(trip_id)
    .fetch_all(conn)
    .await?;
    Ok(rows.into_iter().map(|(i,)| i).collect())
}

/// After trip `trip_id`'s detections were replaced: its extent and passes, the passes
/// of earlier trips over the sites in `created`, and the aggregates of the sites in
/// `before` (what the trip touched before) and of every site it touches now.
pub async fn refresh(
    tx: &mut PgConnection,
    trip_id: i64,
    before: &[i64],
    created: &[i64],
) -> Result<(), DbError> {
    sqlx::query("DELETE FROM trip_extent WHERE trip_id = $1")
        .bind(trip_id)
        .execute(&mut *tx)
        .await?;
    sqlx::query(
        "INSERT INTO trip_extent (trip_id, line, from_m, to_m)
         SELECT trip_id, line, min(chainage_m), max(chainage_m)
           FROM trip_position WHERE trip_id = $1 GROUP BY trip_id, line",
    )
    .bind(trip_id)
    .execute(&mut *tx)
    .await?;
    sqlx::query("DELETE FROM site_pass WHERE trip_id = $1")
        .bind(trip_id)
        .execute(&mut *tx)
        .await?;
    // Every site the trip ran over, or detected (a detection at an end of its extent).
    sqlx::query(
        "WITH over AS (
            SELECT s.id FROM trip_extent e
              JOIN defect_site s ON s.line = e.line AND s.chainage_m BETWEEN e.from_m AND e.to_m
             WHERE e.trip_id = $1
            UNION SELECT site_id FROM trip_detection WHERE trip_id = $1 AND site_id IS NOT NULL)
         INSERT INTO site_pass (site_id, trip_id, seen_at, detections, peak_aba_m_per_s2)
         SELECT o.id, t.id, coalesce(t.recorded_at, t.created_at), count(d.seq),
                max(d.peak_aba_m_per_s2)
           FROM over o
           CROSS JOIN trip t
           LEFT JOIN trip_detection d ON d.trip_id = t.id AND d.site_id = o.id
          WHERE t.id = $1
          GROUP BY o.id, t.id",
    )
    .bind(trip_id)
    .execute(&mut *tx)
    .await?;
    // Earlier processed trips over the new sites passed them without a detection.
    sqlx::query(
        "INSERT INTO site_pass (site_id, trip_id, seen_at, detections)
         SELECT s.id, t.id, coalesce(t.recorded_at, t.created_at), 0
           FROM defect_site s
           JOIN trip_extent e ON e.line = s.line AND s.chainage_m BETWEEN e.from_m AND e.to_m
           JOIN trip t ON t.id = e.trip_id
          WHERE s.id = ANY($1) AND e.trip_id <> $2
         ON CONFLICT DO NOTHING",
    )
    .bind(created)
    .bind(trip_id)
    .execute(&mut *tx)
    .await?;
    let mut affected: Vec<i64> = before.to_vec();
    affected.extend(touched_by(&mut *tx, trip_id).await?);
    affected.extend_from_slice(created);
    affected.sort_unstable();
    affected.dedup();
    update_aggregates(tx, &affected).await?;
    sqlx::query(
        "DELETE FROM defect_site s
          WHERE s.id = ANY($1) AND s.verdict IS NULL
            AND NOT EXISTS (SELECT 1 FROM trip_detection d WHERE d.site_id = s.id)",
    )
    .bind(&affected)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// A site's aggregates as computed from its detections and passes.
#[derive(Debug, sqlx::FromRow)]
struct Aggregate {
    id: i64,
    chainage_m: Option<f64>,
    track: Option<String>,
    lat_deg: Option<f64>,
    lon_deg: Option<f64>,
    kind: Option<String>,
    first_seen: Option<DateTime<Utc>>,
    last_seen: Option<DateTime<Utc>>,
    passes_detected: i64,
    passes_over: i64,
    peak: Option<f64>,
    depth_m: Option<f64>,
    depth_ln_sd: Option<f64>,
    length_m: Option<f64>,
    length_ln_sd: Option<f64>,
}

/// Recomputes the aggregates of `ids`: mean position of the detections, majority
/// kind (ties: squat, joint, weld), passes, first/last seen, largest peak, and the size
/// of the latest detecting pass (geometric mean of its squat estimates) with the
/// severity it gives.
async fn update_aggregates(tx: &mut PgConnection, ids: &[i64]) -> Result<(), DbError> {
    if ids.is_empty() {
        return Ok(());
    }
    let rows: Vec<Aggregate> = sqlx::query_as(
        "SELECT s.id,
                (SELECT avg(chainage_m) FROM trip_detection WHERE site_id = s.id) AS chainage_m,
                (SELECT track FROM trip_detection WHERE site_id = s.id AND track IS NOT NULL
                  GROUP BY track ORDER BY count(*) DESC, track LIMIT 1) AS track,
                (SELECT avg(lat_deg) FROM trip_detection WHERE site_id = s.id) AS lat_deg,
                (SELECT avg(lon_deg) FROM trip_detection WHERE site_id = s.id) AS lon_deg,
                (SELECT kind FROM trip_detection WHERE site_id = s.id GROUP BY kind
                  ORDER BY count(*) DESC,
                           CASE kind WHEN 'squat' THEN 0 WHEN 'insulated_joint' THEN 1 ELSE 2 END
                  LIMIT 1) AS kind,
                (SELECT min(seen_at) FROM site_pass WHERE site_id = s.id AND detections > 0)
                    AS first_seen,
                (SELECT max(seen_at) FROM site_pass WHERE site_id = s.id AND detections > 0)
                    AS last_seen,
                (SELECT count(*) FROM site_pass WHERE site_id = s.id AND detections > 0)
                    AS passes_detected,
                (SELECT count(*) FROM site_pass WHERE site_id = s.id) AS passes_over,
                (SELECT max(peak_aba_m_per_s2) FROM trip_detection WHERE site_id = s.id) AS peak,
                z.depth_m, z.depth_ln_sd, z.length_m, z.length_ln_sd
           FROM defect_site s
           LEFT JOIN LATERAL (
                SELECT exp(avg(ln(d.depth_m))) AS depth_m, max(d.depth_ln_sd) AS depth_ln_sd,
                       exp(avg(ln(d.length_m))) AS length_m, max(d.length_ln_sd) AS length_ln_sd
                  FROM trip_detection d
                 WHERE d.site_id = s.id AND d.depth_m > 0 AND d.length_m > 0
                   AND d.trip_id = (SELECT p.trip_id FROM site_pass p
                                     WHERE p.site_id = s.id AND p.detections > 0
                                       AND EXISTS (SELECT 1 FROM trip_detection q
                                                    WHERE q.site_id = s.id AND q.trip_id = p.trip_id
                                                      AND q.depth_m > 0)
                                     ORDER BY p.seen_at DESC, p.trip_id DESC LIMIT 1)) z ON true
          WHERE s.id = ANY($1)",
    )
    .bind(ids)
    .fetch_all(&mut *tx)
    .await?;
    // One statement for every site. A site without detections has only its passes
    // updated (it has a verdict, or is deleted after this).
    let severity: Vec<Option<&str>> = rows
        .iter()
        .map(|r| match (r.kind.as_deref(), r.depth_m, r.length_m) {
            (Some("squat"), Some(d), Some(l)) => Some(Severity::of_squat(d, l).name()),
            _ => None,
        })
        .collect();
    // The size stands only with the severity it gives.
    let sized = |i: usize, v: Option<f64>| severity[i].and(v);
    let count = |n: i64| i32::try_from(n).unwrap_or(i32::MAX);
    sqlx::query(
        "UPDATE defect_site s SET
                chainage_m = coalesce(a.chainage_m, s.chainage_m),
                track = CASE WHEN a.kind IS NULL THEN s.track ELSE a.track END,
                lat_deg = CASE WHEN a.kind IS NULL THEN s.lat_deg ELSE a.lat_deg END,
                lon_deg = CASE WHEN a.kind IS NULL THEN s.lon_deg ELSE a.lon_deg END,
                kind = coalesce(a.kind, s.kind),
                passes_detected = a.passes_detected, passes_over = a.passes_over,
                first_seen = CASE WHEN a.kind IS NULL THEN s.first_seen ELSE a.first_seen END,
                last_seen = CASE WHEN a.kind IS NULL THEN s.last_seen ELSE a.last_seen END,
                peak_aba_max_m_per_s2 = CASE WHEN a.kind IS NULL THEN s.peak_aba_max_m_per_s2 ELSE a.peak END,
                severity = CASE WHEN a.kind IS NULL THEN s.severity ELSE a.severity END,
                depth_m = CASE WHEN a.kind IS NULL THEN s.depth_m ELSE a.depth_m END,
                depth_ln_sd = CASE WHEN a.kind IS NULL THEN s.depth_ln_sd ELSE a.depth_ln_sd END,
                length_m = CASE WHEN a.kind IS NULL THEN s.length_m ELSE a.length_m END,
                length_ln_sd = CASE WHEN a.kind IS NULL THEN s.length_ln_sd ELSE a.length_ln_sd END,
                updated_at = now()
           FROM unnest($1::int8[], $2::float8[], $3::text[], $4::float8[], $5::float8[],
                       $6::text[], $7::timestamptz[], $8::timestamptz[], $9::int4[],
                       $10::int4[], $11::float8[], $12::text[], $13::float8[], $14::float8[],
                       $15::float8[], $16::float8[])
                AS a(id, chainage_m, track, lat_deg, lon_deg, kind, first_seen, last_seen,
                     passes_detected, passes_over, peak, severity, depth_m, depth_ln_sd,
                     length_m, length_ln_sd)
          WHERE s.id = a.id",
    )
    .bind(rows.iter().map(|r| r.id).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.chainage_m).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.track.clone()).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.lat_deg).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.lon_deg).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.kind.clone()).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.first_seen).collect::<Vec<_>>())
    .bind(rows.iter().map(|r| r.last_seen).collect::<Vec<_>>())
    .bind(
        rows.iter()
            .map(|r| {
                if r.kind.is_some() {
                    count(r.passes_detected)
                } else {
                    0
                }
            })
            .collect::<Vec<_>>(),
    )
    .bind(
        rows.iter()
            .map(|r| count(r.passes_over))
            .collect::<Vec<_>>(),
    )
    .bind(rows.iter().map(|r| r.peak).collect::<Vec<_>>())
    .bind(severity.clone())
    .bind(
        rows.iter()
            .enumerate()
            .map(|(i, r)| sized(i, r.depth_m))
            .collect::<Vec<_>>(),
    )
    .bind(
        rows.iter()
            .enumerate()
            .map(|(i, r)| sized(i, r.depth_ln_sd))
            .collect::<Vec<_>>(),
    )
    .bind(
        rows.iter()
            .enumerate()
            .map(|(i, r)| sized(i, r.length_m))
            .collect::<Vec<_>>(),
    )
    .bind(
        rows.iter()
            .enumerate()
            .map(|(i, r)| sized(i, r.length_ln_sd))
            .collect::<Vec<_>>(),
    )
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// An engineer's verdict on a site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Confirmed,
    Rejected,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Confirmed => "confirmed",
            Self::Rejected => "rejected",
        }
    }
}

/// A site as stored, SI.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SiteRecord {
    pub id: i64,
    pub line: String,
    pub rail: String,
    pub chainage_m: f64,
    pub track: Option<String>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
    pub kind: String,
    pub severity: Option<String>,
    pub depth_m: Option<f64>,
    pub depth_ln_sd: Option<f64>,
    pub length_m: Option<f64>,
    pub length_ln_sd: Option<f64>,
    pub first_seen: Option<DateTime<Utc>>,
    pub last_seen: Option<DateTime<Utc>>,
    pub passes_detected: i32,
    pub passes_over: i32,
    pub peak_aba_max_m_per_s2: Option<f64>,
    pub verdict: Option<String>,
    pub verdict_comment: Option<String>,
    pub verdict_at: Option<DateTime<Utc>>,
    pub updated_at: DateTime<Utc>,
}

/// Decoded by position ([`COLUMNS`]' order): a map of 10 000 sites spent a fifth of its
/// time looking columns up by name.
impl<'r> sqlx::FromRow<'r, sqlx::postgres::PgRow> for SiteRecord {
    fn from_row(row: &'r sqlx::postgres::PgRow) -> Result<Self, sqlx::Error> {
        use sqlx::Row;
        Ok(Self {
            id: row.try_get(0)?,
            line: row.try_get(1)?,
            rail: row.try_get(2)?,
            chainage_m: row.try_get(3)?,
            track: row.try_get(4)?,
            lat_deg: row.try_get(5)?,
            lon_deg: row.try_get(6)?,
            kind: row.try_get(7)?,
            severity: row.try_get(8)?,
            depth_m: row.try_get(9)?,
            depth_ln_sd: row.try_get(10)?,
            length_m: row.try_get(11)?,
            length_ln_sd: row.try_get(12)?,
            first_seen: row.try_get(13)?,
            last_seen: row.try_get(14)?,
            passes_detected: row.try_get(15)?,
            passes_over: row.try_get(16)?,
            peak_aba_max_m_per_s2: row.try_get(17)?,
            verdict: row.try_get(18)?,
            verdict_comment: row.try_get(19)?,
            verdict_at: row.try_get(20)?,
            updated_at: row.try_get(21)?,
        })
    }
}

const COLUMNS: &str = "id, line, rail, chainage_m, track, lat_deg, lon_deg, kind, severity, \
                       depth_m, depth_ln_sd, length_m, length_ln_sd, first_seen, last_seen, \
                       passes_detected, passes_over, peak_aba_max_m_per_s2, verdict, \
                       verdict_comment, verdict_at, updated_at";

/// The squat map's filters (SI; `None`: any).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SiteQuery {
    pub line: String,
    pub from_m: Option<f64>,
    pub to_m: Option<f64>,
    pub kind: Option<String>,
    pub severity: Option<String>,
    /// Seen (detected) at or after this.
    pub since: Option<DateTime<Utc>>,
    /// `confirmed`, `rejected`, or `none` (no verdict yet).
    pub verdict: Option<String>,
    pub limit: i64,
}

/// The squat map's statement: a line's sites by chainage, filtered.
static LIST_SQL: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "SELECT {COLUMNS} FROM defect_site
          WHERE line = $1
            AND ($2::float8 IS NULL OR chainage_m >= $2)
            AND ($3::float8 IS NULL OR chainage_m <= $3)
            AND ($4::text IS NULL OR kind = $4)
            AND ($5::text IS NULL OR severity = $5)
            AND ($6::timestamptz IS NULL OR last_seen >= $6)
            AND ($7::text IS NULL OR coalesce(verdict, 'none') = $7)
          ORDER BY chainage_m, id
          LIMIT $8"
    )
});

/// The sites of a line section, by chainage.
pub async fn list<'c>(
    conn: impl PgExecutor<'c> + 'c,
    q: &SiteQuery,
) -> Result<Vec<SiteRecord>, DbError> {
    use futures_util::TryStreamExt;
    stream(conn, q.clone()).try_collect().await
}

/// [`list`] as rows arrive, for an answer that is written while they do.
pub fn stream<'c>(
    conn: impl PgExecutor<'c> + 'c,
    q: SiteQuery,
) -> futures_util::stream::BoxStream<'c, Result<SiteRecord, DbError>> {
    use futures_util::StreamExt;
    sqlx::query_as::<_, SiteRecord>(sqlx::AssertSqlSafe(LIST_SQL.as_str()))
        .bind(q.line)
        .bind(q.from_m)
        .bind(q.to_m)
        .bind(q.kind)
        .bind(q.severity)
        .bind(q.since)
        .bind(q.verdict)
        .bind(q.limit)
        .fetch(conn)
        .map(|r| r.map_err(DbError::from))
        .boxed()
}

/// Whether any trip ran on `line` (its squat map exists, possibly empty).
pub async fn line_known(conn: impl PgExecutor<'_>, line: &str) -> Result<bool, DbError> {
    let (b,): (bool,) = sqlx::query_as(
        "SELECT EXISTS (SELECT 1 FROM trip_position WHERE line = $1)
             OR EXISTS (SELECT 1 FROM defect_site WHERE line = $1)",
    )
    .bind(line)
    .fetch_one(conn)
    .await?;
    Ok(b)
}

pub async fn get(conn: impl PgExecutor<'_>, id: i64) -> Result<Option<SiteRecord>, DbError> {
    let sql = format!("SELECT {COLUMNS} FROM defect_site WHERE id = $1");
    Ok(sqlx::query_as::<_, SiteRecord>(sqlx::AssertSqlSafe(sql))
        .bind(id)
        .fetch_optional(conn)
        .await?)
}

/// One pass over a site.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow, Serialize)]
pub struct PassRecord {
    pub trip_id: i64,
    pub seen_at: DateTime<Utc>,
    pub detections: i32,
    pub peak_aba_m_per_s2: Option<f64>,
}

/// A site's passes, oldest first.
pub async fn passes(conn: impl PgExecutor<'_>, site_id: i64) -> Result<Vec<PassRecord>, DbError> {
    Ok(sqlx::query_as::<_, PassRecord>(
        "SELECT trip_id, seen_at, detections, peak_aba_m_per_s2 FROM site_pass
          WHERE site_id = $1 ORDER BY seen_at, trip_id",
    )
    .bind(site_id)
    .fetch_all(conn)
    .await?)
}

/// Records a verdict; `None` when the site does not exist.
pub async fn set_verdict(
    conn: impl PgExecutor<'_>,
    site_id: i64,
    verdict: Verdict,
    comment: Option<&str>,
) -> Result<Option<SiteRecord>, DbError> {
    let sql = format!(
        "UPDATE defect_site SET verdict = $2, verdict_comment = $3, verdict_at = now(),
                updated_at = now()
          WHERE id = $1 RETURNING {COLUMNS}"
    );
    Ok(sqlx::query_as::<_, SiteRecord>(sqlx::AssertSqlSafe(sql))
        .bind(site_id)
        .bind(verdict.as_str())
        .bind(comment)
        .fetch_optional(conn)
        .await?)
}

/// Sites with a verdict on `line` (labelled training data).
pub async fn with_verdicts(
    conn: impl PgExecutor<'_>,
    line: &str,
) -> Result<Vec<SiteRecord>, DbError> {
    let sql = format!(
        "SELECT {COLUMNS} FROM defect_site WHERE line = $1 AND verdict IS NOT NULL
          ORDER BY chainage_m"
    );
    Ok(sqlx::query_as::<_, SiteRecord>(sqlx::AssertSqlSafe(sql))
        .bind(line)
        .fetch_all(conn)
        .await?)
}
