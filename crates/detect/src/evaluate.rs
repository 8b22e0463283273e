//! The evaluation protocol of `shared/spec/detection.md`.
//!
//! - A **passage** is one vertical channel passing one known defect; it is a **hit**
//!   when a detection of that channel of the defect's class lies within
//!   ±`hit_radius_m` of the defect (same line and rail, after position mapping).
//! - Hit rates per target (squats by severity, joints, welds) and per speed band of
//!   the passage, with counts.
//! - **Confusion** of each passage: the class of the most probable detection of the
//!   channel within ±`hit_radius_m`, or `none`.
//! - **False alarms**: detections farther than `exclusion_radius_m` from every known
//!   defect of their rail, per channel-km of such defect-free track, also per speed
//!   band. The defect-free length of a channel is the rail it passes while its axle is
//!   farther than `exclusion_radius_m` from every known defect of its rail, measured on
//!   the 50 ms grid of [`TripLayout::distance_m`].

use std::collections::BTreeMap;
use std::fmt::Write as _;

use bundle::{Defect, DefectKind, Severity};
use serde::Serialize;

use crate::channel::{Detection, class_of};
use crate::layout::TripLayout;
use crate::train::Confusion;
use crate::{Class, DetectError};

/// Speed bands of the report, km/h: `[lo, hi)`; the last is closed.
pub const SPEED_BANDS_KMH: [(u32, u32); 6] = [
    (40, 60),
    (60, 80),
    (80, 100),
    (100, 120),
    (120, 140),
    (140, 160),
];

/// Unchecked protocol settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EvalParams {
    /// A hit lies within ± this of the defect, m.
    pub hit_radius_m: f64,
    /// Track within ± this of a known defect is not defect-free, m.
    pub exclusion_radius_m: f64,
}

impl Default for EvalParams {
    /// The spec's ±0.5 m; 2 m around defects.
    fn default() -> Self {
        Self {
            hit_radius_m: 0.5,
            exclusion_radius_m: 2.0,
        }
    }
}

/// What is looked for at a known defect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// A light squat.
    SquatLight,
    /// A moderate squat.
    SquatModerate,
    /// A severe squat.
    SquatSevere,
    /// An insulated joint.
    InsulatedJoint,
    /// A weld.
    Weld,
}

impl Target {
    /// The target of a known defect; `None` for kind `other`.
    pub fn of(d: &Defect) -> Option<Self> {
        Some(match (d.kind, d.severity) {
            (DefectKind::Squat, Some(Severity::Light)) => Self::SquatLight,
            (DefectKind::Squat, Some(Severity::Moderate)) => Self::SquatModerate,
            (DefectKind::Squat, _) => Self::SquatSevere,
            (DefectKind::InsulatedJoint, _) => Self::InsulatedJoint,
            (DefectKind::Weld, _) => Self::Weld,
            (DefectKind::Other, _) => return None,
        })
    }

    /// Name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::SquatLight => "squat light",
            Self::SquatModerate => "squat moderate",
            Self::SquatSevere => "squat severe",
            Self::InsulatedJoint => "insulated joint",
            Self::Weld => "weld",
        }
    }
}

/// Hits out of passages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Tally {
    /// Passages found.
    pub hits: usize,
    /// Passages.
    pub passages: usize,
}

impl Tally {
    /// Hit rate in percent, `None` without passages.
    pub fn percent(&self) -> Option<f64> {
        #[allow(clippy::cast_precision_loss)]
        (self.passages > 0).then(|| 100.0 * self.hits as f64 / self.passages as f64)
    }
}

/// False alarms on a stretch of defect-free rail.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct FalseAlarms {
    /// Detections matching no known defect.
    pub count: usize,
    /// Defect-free channel-km passed.
    pub channel_km: f64,
}

impl FalseAlarms {
    /// Per channel-km, `None` without track.
    pub fn per_channel_km(&self) -> Option<f64> {
        #[allow(clippy::cast_precision_loss)]
        (self.channel_km > 0.0).then(|| self.count as f64 / self.channel_km)
    }
}

/// The protocol's figures.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Evaluation {
    /// Per target.
    pub by_target: BTreeMap<Target, Tally>,
    /// Per target and speed band (`"80-100"` km/h; `"other"` outside the bands).
    pub by_target_and_band: BTreeMap<Target, BTreeMap<String, Tally>>,
    /// Passages' true class against the class called there.
    pub confusion: Confusion,
    /// Over all defect-free track.
    pub false_alarms: FalseAlarms,
    /// Per speed band.
    pub false_alarms_by_band: BTreeMap<String, FalseAlarms>,
}

/// One trip to evaluate: its layout, ground truth and detections.
#[derive(Debug, Clone, Copy)]
pub struct TripResult<'a> {
    /// The trip's geometry.
    pub layout: &'a TripLayout,
    /// Its known defects.
    pub defects: &'a [Defect],
    /// What the detector reported.
    pub detections: &'a [Detection],
}

/// The band of a speed, as named in reports.
pub fn band_of(speed_m_per_s: f64) -> String {
    let kmh = speed_m_per_s * 3.6;
    for (i, (lo, hi)) in SPEED_BANDS_KMH.iter().enumerate() {
        let last = i + 1 == SPEED_BANDS_KMH.len();
        if kmh >= f64::from(*lo) && (kmh < f64::from(*hi) || (last && kmh <= f64::from(*hi))) {
            return format!("{lo}-{hi}");
        }
    }
    "other".to_owned()
}

fn near_known_defect(defects: &[Defect], d: &Detection, radius: f64) -> bool {
    defects.iter().any(|k| {
        k.line == d.place.line
            && k.rail == d.place.rail
            && (k.chainage_m - d.place.chainage_m).abs() <= radius
    })
}

/// Rail passed by channel `ch` farther than `exclusion_radius_m` from every known
/// defect of its rail, km, by speed band ([`band_of`]), on the layout's 50 ms grid.
pub fn defect_free_km_by_band(
    layout: &TripLayout,
    ch: usize,
    defects: &[Defect],
    exclusion_radius_m: f64,
) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    let (t0, t1) = layout.covered_s();
    let step = 0.05;
    let mut t = t0;
    while t + step <= t1 {
        if let (Some(a), Some(b), Some(v)) = (
            layout.place(ch, t),
            layout.place(ch, t + step),
            layout.speed_at(t + 0.5 * step),
        ) {
            let free = !defects.iter().any(|k| {
                k.line == a.line
                    && k.rail == a.rail
                    && (k.chainage_m - a.chainage_m).abs() <= exclusion_radius_m
            });
            if free && a.line == b.line {
                *out.entry(band_of(v)).or_insert(0.0) +=
                    (b.chainage_m - a.chainage_m).abs() / 1000.0;
            }
        }
        t += step;
    }
    out
}

/// Evaluates `trips` by the protocol (module docs).
pub fn evaluate(trips: &[TripResult<'_>], params: EvalParams) -> Result<Evaluation, DetectError> {
    let valid = params.hit_radius_m.is_finite()
        && params.hit_radius_m > 0.0
        && params.exclusion_radius_m.is_finite()
        && params.exclusion_radius_m >= params.hit_radius_m;
    if !valid {
        return Err(DetectError::InvalidParam {
            field: "exclusion_radius_m",
            reason: "radii must be finite, hit_radius_m > 0, exclusion_radius_m >= hit_radius_m"
                .to_owned(),
        });
    }
    let mut ev = Evaluation::default();
    for trip in trips {
        for ch in trip.layout.vertical_channels() {
            let own: Vec<&Detection> = trip.detections.iter().filter(|d| d.channel == ch).collect();
            for p in trip.layout.passages(ch, trip.defects) {
                let defect = &trip.defects[p.defect];
                let (Some(target), Some(truth)) = (Target::of(defect), class_of(defect.kind))
                else {
                    continue;
                };
                let near: Vec<&&Detection> = own
                    .iter()
                    .filter(|d| {
                        d.place.line == defect.line
                            && d.place.rail == defect.rail
                            && (d.place.chainage_m - defect.chainage_m).abs() <= params.hit_radius_m
                    })
                    .collect();
                let calls = near.iter().map(|d| (d.class, d.probability));
                ev.add_passage(target, truth, calls, band_of(p.speed_m_per_s));
            }
            for d in &own {
                if !near_known_defect(trip.defects, d, params.exclusion_radius_m) {
                    ev.false_alarms.count += 1;
                    ev.false_alarms_by_band
                        .entry(band_of(d.speed_m_per_s))
                        .or_default()
                        .count += 1;
                }
            }
            for (band, km) in
                defect_free_km_by_band(trip.layout, ch, trip.defects, params.exclusion_radius_m)
            {
                ev.false_alarms.channel_km += km;
                ev.false_alarms_by_band.entry(band).or_default().channel_km += km;
            }
        }
    }
    Ok(ev)
}

impl Evaluation {
    /// Counts one passage of a known defect of class `truth` whose channel made `calls`
    /// (class, probability) within the hit radius: a hit when one is of its class; the
    /// most probable one is its confusion entry (`none` without calls).
    fn add_passage(
        &mut self,
        target: Target,
        truth: Class,
        calls: impl Iterator<Item = (Class, f64)> + Clone,
        band: String,
    ) {
        let hit = calls.clone().any(|(c, _)| c == truth);
        let called = calls
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(Class::None, |(c, _)| c);
        self.confusion.add(truth, called);
        for tally in [
            self.by_target.entry(target).or_default(),
            self.by_target_and_band
                .entry(target)
                .or_default()
                .entry(band)
                .or_default(),
        ] {
            tally.passages += 1;
            tally.hits += usize::from(hit);
        }
    }

    /// The report as plain-text tables (the CLI's `evaluate`).
    pub fn table(&self) -> String {
        let mut s = String::new();
        let pct = |t: &Tally| t.percent().map_or("—".to_owned(), |p| format!("{p:.1} %"));
        let _ = writeln!(s, "hit rate per target (hits / passages):");
        for (target, t) in &self.by_target {
            let _ = writeln!(
                s,
                "  {:<16} {:>5} / {:<5} {}",
                target.name(),
                t.hits,
                t.passages,
                pct(t)
            );
        }
        let _ = writeln!(s, "by speed band, km/h:");
        for (target, bands) in &self.by_target_and_band {
            let cells: Vec<String> = bands
                .iter()
                .map(|(b, t)| format!("{b}: {}/{} {}", t.hits, t.passages, pct(t)))
                .collect();
            let _ = writeln!(s, "  {:<16} {}", target.name(), cells.join(", "));
        }
        let _ = writeln!(s, "confusion at passages (true → called):");
        let names = ["none", "squat", "joint", "weld"];
        let _ = writeln!(
            s,
            "  {:<8} {:>7} {:>7} {:>7} {:>7}",
            "", names[0], names[1], names[2], names[3]
        );
        for (i, row) in self.confusion.counts.iter().enumerate().skip(1) {
            let _ = writeln!(
                s,
                "  {:<8} {:>7} {:>7} {:>7} {:>7}",
                names[i], row[0], row[1], row[2], row[3]
            );
        }
        let fa = |f: &FalseAlarms| {
            f.per_channel_km()
                .map_or("—".to_owned(), |r| format!("{r:.2} per channel-km"))
        };
        let _ = writeln!(
            s,
            "false alarms: {} on {:.2} channel-km of defect-free track = {}",
            self.false_alarms.count,
            self.false_alarms.channel_km,
            fa(&self.false_alarms)
        );
        for (b, f) in &self.false_alarms_by_band {
            let _ = writeln!(
                s,
                "  {b:<8} {} on {:.2} channel-km = {}",
                f.count,
                f.channel_km,
                fa(f)
            );
        }
        s
    }
}

/// A detection as a detections CSV holds it (`squatwatch detect`, the API): no speed,
/// no layout.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionRow {
    /// The trip (empty for one bundle's CSV).
    pub trip: String,
    /// The channel.
    pub channel: usize,
    /// Line.
    pub line: String,
    /// Chainage, m.
    pub chainage_m: f64,
    /// Rail.
    pub rail: bundle::Rail,
    /// The class called.
    pub class: Class,
    /// `P(class)`.
    pub probability: f64,
}

/// The protocol from a detections CSV and a ground truth alone (`squatwatch
/// evaluate`), without the trips' layouts:
/// - the channels over a rail are those with at least one detection on it (per trip);
///   each is taken to have passed every known defect of that rail and line once;
/// - false alarms are counted on `free_m` (chainage ranges of defect-free track, or the
///   whole span of the detections when empty), less ±`exclusion_radius_m` around each
///   known defect there, times the channels over the rail; speed bands are `all`.
pub fn evaluate_rows(
    rows: &[DetectionRow],
    truth: &[Defect],
    free_m: &[(f64, f64)],
    params: EvalParams,
) -> Result<Evaluation, DetectError> {
    let ok = params.hit_radius_m.is_finite()
        && params.hit_radius_m > 0.0
        && params.exclusion_radius_m.is_finite()
        && params.exclusion_radius_m >= params.hit_radius_m;
    if !ok {
        return Err(DetectError::InvalidParam {
            field: "exclusion_radius_m",
            reason: "radii must be finite, hit_radius_m > 0, exclusion_radius_m >= hit_radius_m"
                .to_owned(),
        });
    }
    if let Some(&(a, b)) = free_m
        .iter()
        .find(|(a, b)| !(a.is_finite() && b.is_finite() && a < b))
    {
        return Err(DetectError::InvalidParam {
            field: "free_m",
            reason: format!("range {a}:{b} m is not increasing"),
        });
    }
    // (trip, channel) → (line, rail) pairs it ran over, from its detections.
    let mut channels: BTreeMap<(String, usize), Vec<(String, bundle::Rail)>> = BTreeMap::new();
    for r in rows {
        let v = channels.entry((r.trip.clone(), r.channel)).or_default();
        if !v.iter().any(|(l, k)| *l == r.line && *k == r.rail) {
            v.push((r.line.clone(), r.rail));
        }
    }
    let band = "all".to_owned();
    let mut ev = Evaluation::default();
    for ((trip, ch), over) in &channels {
        let own: Vec<&DetectionRow> = rows
            .iter()
            .filter(|r| &r.trip == trip && r.channel == *ch)
            .collect();
        for d in truth {
            if !over.iter().any(|(l, k)| *l == d.line && *k == d.rail) {
                continue;
            }
            let (Some(target), Some(class)) = (Target::of(d), class_of(d.kind)) else {
                continue;
            };
            let near: Vec<&&DetectionRow> = own
                .iter()
                .filter(|r| {
                    r.line == d.line
                        && r.rail == d.rail
                        && (r.chainage_m - d.chainage_m).abs() <= params.hit_radius_m
                })
                .collect();
            let calls = near.iter().map(|r| (r.class, r.probability));
            ev.add_passage(target, class, calls, band.clone());
        }
        for (line, rail) in over {
            let span = if free_m.is_empty() {
                let cs = own
                    .iter()
                    .filter(|r| r.line == *line && r.rail == *rail)
                    .map(|r| r.chainage_m);
                let (lo, hi) = cs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), c| {
                    (a.min(c), b.max(c))
                });
                vec![(lo, hi)]
            } else {
                free_m.to_vec()
            };
            for (a, b) in span {
                let inside = |c: f64| c >= a && c <= b;
                let excluded: f64 = truth
                    .iter()
                    .filter(|d| d.line == *line && d.rail == *rail && inside(d.chainage_m))
                    .map(|_| 2.0 * params.exclusion_radius_m)
                    .sum();
                let km = ((b - a) - excluded).max(0.0) / 1000.0;
                ev.false_alarms.channel_km += km;
                ev.false_alarms_by_band
                    .entry(band.clone())
                    .or_default()
                    .channel_km += km;
                let count = own
                    .iter()
                    .filter(|r| r.line == *line && r.rail == *rail && inside(r.chainage_m))
                    .filter(|r| {
                        !truth.iter().any(|d| {
                            d.line == r.line
                                && d.rail == r.rail
                                && (d.chainage_m - r.chainage_m).abs() <= params.exclusion_radius_m
                        })
                    })
                    .count();
                ev.false_alarms.count += count;
                ev.false_alarms_by_band
                    .entry(band.clone())
                    .or_default()
                    .count += count;
            }
        }
    }
    Ok(ev)
}
