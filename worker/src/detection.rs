//! The detection jobs: `process_trip` (a trip's detections with one model) and
//! `train_model` (a model from its dataset definition). Both read trips back from the
//! database and the recording store; the computation is `detect`'s.

mod process;
mod train;
mod window_reader;

use std::sync::Arc;

use bundle::layout;
use db::PgPool;
use db::trips::{self, TripRecord};
use detect::channel::PlainTrack;
use detect::dataset::LabelledTrip;
use detect::layout::TripLayout;

use crate::{JobFailure, Registry};

pub use process::ProcessTrip;
pub use train::TrainModel;

/// What the detection jobs need besides their arguments.
#[derive(Clone)]
pub struct Settings {
    /// Green's functions of the datasets' campaigns.
    pub green: Arc<dyn synth::GreenSource + Send + Sync>,
    /// How detections cluster into sites.
    pub sites: detect::sites::SiteParams,
}

impl std::fmt::Debug for Settings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Settings")
            .field("sites", &self.sites)
            .finish_non_exhaustive()
    }
}

impl Default for Settings {
    /// Green's functions computed in process; sites ±1 m.
    fn default() -> Self {
        Self {
            green: Arc::new(synth::ComputeGreen),
            sites: detect::sites::SiteParams::default(),
        }
    }
}

/// Registers both kinds.
pub fn register(r: &mut Registry, s: Settings) {
    r.register(db::detections::PROCESS_KIND, ProcessTrip { sites: s.sites })
        .register(
            db::models::TRAIN_KIND,
            TrainModel {
                green: s.green,
                sites: s.sites,
            },
        );
}

/// A failure to retry: the database or the blob store, out of reach for now.
fn retry(kind: &str) -> impl Fn(&dyn std::fmt::Display) -> JobFailure + '_ {
    move |e| JobFailure::Retryable(format!("{kind}: {e}"))
}

/// A stored trip as the detector reads it.
struct StoredTrip {
    record: TripRecord,
    labelled: LabelledTrip,
    /// Its position fixes, in time order.
    fixes: Vec<bundle::Fix>,
}

/// Loads trip `trip_id` (its layout from the stored trip.json and fixes, and its
/// ground truth). `Ok(None)`: no such trip.
async fn load_trip(pool: &PgPool, trip_id: i64) -> Result<Option<StoredTrip>, JobFailure> {
    let kind = "loading a trip";
    let Some(record) = trips::get_trip(pool, trip_id)
        .await
        .map_err(|e| retry(kind)(&e))?
    else {
        return Ok(None);
    };
    let fixes: Vec<bundle::Fix> = trips::trip_positions(pool, trip_id, f64::MIN, f64::MAX)
        .await
        .map_err(|e| retry(kind)(&e))?
        .into_iter()
        .map(|p| bundle::Fix {
            t_s: p.t_s,
            line: p.line,
            chainage_m: p.chainage_m,
            speed_m_s: p.speed_m_s,
            track: p.track,
            lat_deg: p.lat_deg,
            lon_deg: p.lon_deg,
        })
        .collect();
    let defects: Vec<bundle::Defect> = trips::trip_defects(pool, trip_id)
        .await
        .map_err(|e| retry(kind)(&e))?
        .iter()
        .filter_map(defect_of)
        .collect();
    // The stored trip.json passed validation at ingest; parsed again for its channels.
    let mut warnings = Vec::new();
    let trip = bundle::parse_trip(&record.trip_json.to_string(), &mut warnings).map_err(|e| {
        JobFailure::Permanent(format!(
            "trip {trip_id}: stored trip.json unreadable: {e:?}"
        ))
    })?;
    let plain = if trips::has_defects_file(pool, trip_id)
        .await
        .map_err(|e| retry(kind)(&e))?
    {
        PlainTrack::AwayFromDefects
    } else {
        PlainTrack::Near(Vec::new())
    };
    let layout = TripLayout::new(
        &trip,
        &fixes,
        record.duration_s,
        bundle::trajectory::SmoothingParams::default(),
    )
    .map_err(|e| JobFailure::Permanent(format!("trip {trip_id}: {e}")))?;
    Ok(Some(StoredTrip {
        labelled: LabelledTrip {
            layout,
            defects,
            plain,
            sample_rate_hz: f64::from(record.sample_rate_hz),
        },
        record,
        fixes,
    }))
}

/// A stored ground-truth row back as the bundle's type (rows were validated at ingest).
fn defect_of(r: &trips::DefectRow) -> Option<bundle::Defect> {
    let value = serde_json::json!({
        "id": r.defect_id, "line": r.line, "chainage_m": r.chainage_m, "rail": r.rail,
        "kind": r.kind, "severity": r.severity, "depth_m": r.depth_m,
        "length_m": r.length_m, "width_m": r.width_m,
    });
    serde_json::from_value(value).ok()
}

/// The blob of channel `ch`'s samples.
fn sample_key(t: &TripRecord, ch: usize) -> String {
    layout::sample_key(&t.blob_prefix, ch)
}
