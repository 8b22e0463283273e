//! Labelled patches of many trips gathered into the columns [`train::train`] reads,
//! with the groups of its cross-validation.
//!
//! **Groups.** The passages of one physical defect stay in one fold, whichever trip
//! they come from: a defect's group is its line, rail and chainage rounded to the
//! metre, so two runs over the same squat (or two campaigns on one line) share it.
//! `none` rows are grouped by line and 200 m of chainage, across trips: every run
//! over a stretch passes the same rail roughness (by both axles, at every speed), and
//! the roughness level wanders over 150 m, so a fold must hold out the stretch itself
//! to estimate the false alarms on track it has not seen.
//!
//! [`train::train`]: crate::train::train

use bundle::Defect;
use serde::{Deserialize, Serialize};

use crate::candidates::{Screen, ScreenParams};
use crate::channel::{ChannelParams, PeakFloors, PlainTrack, labelled_patches};
use crate::evaluate::defect_free_km_by_band;
use crate::features::{FeatureDef, PatchExtractor};
use crate::layout::TripLayout;
use crate::size::SizeRow;
use crate::train::{Dataset, Screened, TrainParams, mix};
use crate::{Class, DetectError};

/// Stretch of plain track whose `none` rows form one group, m.
const NONE_GROUP_M: f64 = 200.0;

/// Row-major labelled patches of any number of trips.
///
/// **Bounded `none` rows.** Plain track gives far more `none` rows than training uses
/// (`TrainParams::max_none_patches`; 94 122 against 15 000 in the default dataset, a
/// gigabyte of patches). A set made [`with_none_cap`](TrainingSet::with_none_cap)
/// keeps only the `none` rows training would choose among all of them: the `cap`
/// smallest keys `(mix(group ^ mix(r)), r)`, `r` the row's index among every row
/// added (the key of `train::selected_rows`), on a max-heap as the rows arrive. Rows
/// stay in the order they came and carry `r` (`train::Screened`), so training on the
/// capped set gives the model training on every row would. Its memory is the defect
/// rows and at most `2·cap` `none` rows whatever the number of trips.
#[derive(Debug, Clone, Default)]
pub struct TrainingSet {
    features: Vec<f32>,
    labels: Vec<Class>,
    groups: Vec<u64>,
    peaks_m_per_s2: Vec<f32>,
    speeds_m_per_s: Vec<f64>,
    /// Depth and length (m) of the squat a row is a passage of, when known.
    squat_sizes_m: Vec<Option<(f64, f64)>>,
    none_channel_km: f64,
    /// At most this many `none` rows are kept; `None`: all.
    none_cap: Option<usize>,
    /// Each stored row's index among every row added, ascending.
    row_ids: Vec<u64>,
    /// Stored rows not yet removed since a later `none` row displaced them.
    alive: Vec<bool>,
    /// Rows displaced and not yet removed (none between the public calls).
    displaced: usize,
    /// Rows added so far, kept or not.
    rows_added: u64,
    /// `none` rows added so far, kept or not.
    none_added: u64,
    /// The kept `none` rows' keys, the largest on top.
    kept_none: std::collections::BinaryHeap<(u64, u64)>,
}

/// One labelled row as [`TrainingSet`] stores it.
struct Row<'a> {
    features: &'a [f32],
    class: Class,
    group: u64,
    peak_m_per_s2: f32,
    speed_m_per_s: f64,
    squat_size_m: Option<(f64, f64)>,
}

/// A 64-bit FNV-1a hash of `bytes`, then mixed: stable across builds and platforms.
pub(crate) fn stable_hash(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in parts {
        for &b in *p {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        // A separator, so ("ab", "c") and ("a", "bc") differ.
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    mix(h)
}

/// The group of a known defect's passages (module docs).
pub fn defect_group(d: &Defect) -> u64 {
    #[allow(clippy::cast_possible_truncation)]
    let metre = d.chainage_m.round() as i64;
    stable_hash(&[
        b"defect",
        d.line.as_bytes(),
        &[d.rail as u8],
        &metre.to_le_bytes(),
    ])
}

/// The group of a `none` row at `chainage_m` on `line`, whichever trip it is from.
pub fn plain_track_group(line: &str, chainage_m: f64) -> u64 {
    #[allow(clippy::cast_possible_truncation)]
    let stretch = (chainage_m / NONE_GROUP_M).floor() as i64;
    stable_hash(&[b"none", line.as_bytes(), &stretch.to_le_bytes()])
}

impl TrainingSet {
    /// An empty set that keeps every row.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty set that keeps at most `max_none_rows` `none` rows: the ones
    /// `train::train` with `max_none_patches = max_none_rows` would use (type docs).
    pub fn with_none_cap(max_none_rows: usize) -> Self {
        Self {
            none_cap: Some(max_none_rows),
            ..Self::default()
        }
    }

    fn push(&mut self, row: &Row<'_>) {
        let r = self.rows_added;
        self.rows_added += 1;
        if row.class == Class::None {
            self.none_added += 1;
            let key = (mix(row.group ^ mix(r)), r);
            if let Some(cap) = self.none_cap {
                if self.kept_none.len() >= cap {
                    match self.kept_none.peek() {
                        Some(&top) if key < top => {
                            self.kept_none.pop();
                            if let Ok(i) = self.row_ids.binary_search(&top.1) {
                                self.alive[i] = false;
                                self.displaced += 1;
                            }
                        }
                        // Not among the `cap` smallest keys (or a cap of 0): dropped.
                        _ => return,
                    }
                }
                self.kept_none.push(key);
            }
        }
        self.features.extend_from_slice(row.features);
        self.labels.push(row.class);
        self.groups.push(row.group);
        self.peaks_m_per_s2.push(row.peak_m_per_s2);
        self.speeds_m_per_s.push(row.speed_m_per_s);
        self.squat_sizes_m.push(row.squat_size_m);
        self.row_ids.push(r);
        self.alive.push(true);
        if self.displaced > self.none_cap.unwrap_or(0).max(1024) {
            self.remove_displaced();
        }
    }

    /// Removes the displaced rows, keeping the others' order.
    fn remove_displaced(&mut self) {
        if self.displaced == 0 {
            return;
        }
        let d = self.features.len() / self.labels.len().max(1);
        let mut kept = 0;
        for i in 0..self.labels.len() {
            if !self.alive[i] {
                continue;
            }
            if kept != i {
                self.features.copy_within(i * d..(i + 1) * d, kept * d);
                self.labels[kept] = self.labels[i];
                self.groups[kept] = self.groups[i];
                self.peaks_m_per_s2[kept] = self.peaks_m_per_s2[i];
                self.speeds_m_per_s[kept] = self.speeds_m_per_s[i];
                self.squat_sizes_m[kept] = self.squat_sizes_m[i];
                self.row_ids[kept] = self.row_ids[i];
            }
            kept += 1;
        }
        self.features.truncate(kept * d);
        self.labels.truncate(kept);
        self.groups.truncate(kept);
        self.peaks_m_per_s2.truncate(kept);
        self.speeds_m_per_s.truncate(kept);
        self.squat_sizes_m.truncate(kept);
        self.row_ids.truncate(kept);
        self.alive.clear();
        self.alive.resize(kept, true);
        self.displaced = 0;
    }

    /// Adds the labelled patches of channel `channel` of a trip, whose samples are
    /// all of `x`.
    #[allow(clippy::too_many_arguments)]
    pub fn add_channel(
        &mut self,
        layout: &TripLayout,
        channel: usize,
        x: &[f32],
        defects: &[Defect],
        plain: &PlainTrack,
        screen: &Screen,
        extractor: &PatchExtractor,
        params: &ChannelParams,
    ) -> Result<(), DetectError> {
        self.none_channel_km +=
            defect_free_km_by_band(layout, channel, defects, params.exclusion_radius_m)
                .values()
                .sum::<f64>();
        for p in labelled_patches(
            layout, channel, x, defects, plain, screen, extractor, params,
        )? {
            let group = match p.defect {
                Some(d) => defect_group(&defects[d]),
                None => plain_track_group(&p.place.line, p.place.chainage_m),
            };
            let size = p.defect.and_then(|d| {
                let k = &defects[d];
                match (p.class, k.depth_m, k.length_m) {
                    (Class::Squat, Some(depth), Some(length)) => Some((depth, length)),
                    _ => None,
                }
            });
            self.push(&Row {
                features: &p.features,
                class: p.class,
                group,
                peak_m_per_s2: p.peak_m_per_s2,
                speed_m_per_s: p.speed_m_per_s,
                squat_size_m: size,
            });
        }
        self.remove_displaced();
        Ok(())
    }

    /// `none` rows screened, kept or not.
    pub fn none_rows_screened(&self) -> u64 {
        self.none_added
    }

    /// Rows kept per class, in [`Class::ALL`] order.
    pub fn rows_per_class(&self) -> [usize; Class::COUNT] {
        let mut n = [0; Class::COUNT];
        for c in &self.labels {
            n[c.index()] += 1;
        }
        n
    }

    /// The squat passages of known size, as the size model reads them.
    pub fn size_rows(&self) -> Vec<SizeRow<'_>> {
        let d = FeatureDef::CURRENT.len();
        self.squat_sizes_m
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                s.map(|(depth_m, length_m)| SizeRow {
                    patch: &self.features[i * d..(i + 1) * d],
                    speed_m_per_s: self.speeds_m_per_s[i],
                    peak_m_per_s2: f64::from(self.peaks_m_per_s2[i]),
                    depth_m,
                    length_m,
                    group: self.groups[i],
                })
            })
            .collect()
    }

    /// Channel-km of defect-free track screened for `none` rows.
    pub fn none_channel_km(&self) -> f64 {
        self.none_channel_km
    }

    /// The set as [`train::train`](crate::train::train) reads it.
    pub fn dataset(&self) -> Dataset<'_> {
        Dataset {
            feature: FeatureDef::CURRENT,
            features: &self.features,
            labels: &self.labels,
            groups: &self.groups,
            peaks_m_per_s2: &self.peaks_m_per_s2,
            none_channel_km: self.none_channel_km,
            screened: self.none_cap.map(|_| Screened {
                row_ids: &self.row_ids,
                none_rows: usize::try_from(self.none_added).unwrap_or(usize::MAX),
            }),
        }
    }
}

/// Format tag of a dataset definition.
pub const DATASET_FORMAT: &str = "squatwatch-dataset/1";

/// What a model is trained on (`docs/detection.md`, "Datasets"): uploaded trips that
/// carry ground truth, and synthetic campaigns generated inside the training job, so a
/// model is reproducible from its definition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetDef {
    /// Must be [`DATASET_FORMAT`].
    pub format: String,
    /// The model's name.
    pub name: String,
    /// Ids of uploaded trips whose `defects.csv` labels their passages.
    #[serde(default)]
    pub trips: Vec<i64>,
    /// `synth` campaigns; every run of each is generated and labelled.
    #[serde(default)]
    pub campaigns: Vec<synth::Campaign>,
    /// Parameter studies whose cases are labelled passages (`simulated`).
    #[serde(default)]
    pub studies: Vec<DatasetStudy>,
    /// The post-filter's peak floors (default: 40 m/s² for squats, 20 for joints and
    /// welds).
    #[serde(default)]
    pub floors: PeakFloors,
    /// The false-alarm budget the threshold is set for, per channel-km.
    #[serde(default = "default_false_alarm_budget")]
    pub max_false_alarms_per_channel_km: f64,
}

fn default_false_alarm_budget() -> f64 {
    TrainParams::default().max_false_alarms_per_channel_km
}

/// A study named by a dataset: each of its cases that ran is a labelled passage of
/// the defects of its scenario, with the scenario's roughness and this sensor noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetStudy {
    /// The study's id.
    pub study_id: i64,
    /// White sensor noise added to every case, rms, m/s² (default: `synth`'s
    /// recorder, 0.3).
    #[serde(default = "default_study_noise")]
    pub noise_rms_m_per_s2: f64,
    /// Seed of the noise.
    #[serde(default)]
    pub seed: u64,
}

fn default_study_noise() -> f64 {
    synth::campaign::RecorderSpec::default().noise_rms_m_per_s2
}

impl DatasetStudy {
    /// The noise its cases are recorded with.
    pub fn noise(&self) -> crate::simulated::SensorNoise {
        crate::simulated::SensorNoise {
            rms_m_per_s2: self.noise_rms_m_per_s2,
            seed: self.seed,
        }
    }
}

/// Most trips one dataset may name.
pub const MAX_DATASET_TRIPS: usize = 1000;
/// Most campaigns one dataset may hold.
pub const MAX_DATASET_CAMPAIGNS: usize = 16;
/// Most studies one dataset may name.
pub const MAX_DATASET_STUDIES: usize = 16;
/// Largest sensor noise a study may be given, rms, m/s² (a hundred times `synth`'s).
pub const MAX_STUDY_NOISE_M_PER_S2: f64 = 30.0;

/// One thing wrong with a dataset definition.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DatasetIssue {
    /// The JSON path of the field, e.g. `campaigns[1]`.
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

impl DatasetDef {
    /// Every finding of a definition on its own (whether its trips exist and carry
    /// ground truth is the caller's to check).
    pub fn issues(&self) -> Vec<DatasetIssue> {
        let mut out = Vec::new();
        let mut bad = |field: String, reason: String| out.push(DatasetIssue { field, reason });
        if self.format != DATASET_FORMAT {
            bad(
                "format".into(),
                format!("must be `{DATASET_FORMAT}`, got `{}`", self.format),
            );
        }
        if self.name.trim().is_empty() || self.name.chars().count() > 100 {
            bad("name".into(), "must be 1 to 100 characters".into());
        } else if self.name.chars().any(char::is_control) {
            bad("name".into(), "must not contain control characters".into());
        }
        if self.trips.is_empty() && self.campaigns.is_empty() && self.studies.is_empty() {
            bad(
                "trips".into(),
                "the dataset is empty: name trips, campaigns or studies".into(),
            );
        }
        if self.trips.len() > MAX_DATASET_TRIPS {
            bad(
                "trips".into(),
                format!(
                    "at most {MAX_DATASET_TRIPS} trips, got {}",
                    self.trips.len()
                ),
            );
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, t) in self.trips.iter().enumerate() {
            if !seen.insert(t) {
                bad(format!("trips[{i}]"), format!("trip {t} is named twice"));
            }
        }
        if self.campaigns.len() > MAX_DATASET_CAMPAIGNS {
            bad(
                "campaigns".into(),
                format!(
                    "at most {MAX_DATASET_CAMPAIGNS} campaigns, got {}",
                    self.campaigns.len()
                ),
            );
        }
        for (i, c) in self.campaigns.iter().enumerate() {
            if let Err(e) = synth::Generator::new(c.clone()) {
                bad(format!("campaigns[{i}]"), e.to_string());
            } else if !campaign_has_defects(c) {
                bad(
                    format!("campaigns[{i}]"),
                    "has no squats, joints or welds: nothing to learn a defect from".into(),
                );
            }
        }
        if self.studies.len() > MAX_DATASET_STUDIES {
            bad(
                "studies".into(),
                format!(
                    "at most {MAX_DATASET_STUDIES} studies, got {}",
                    self.studies.len()
                ),
            );
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, st) in self.studies.iter().enumerate() {
            if st.study_id < 1 {
                bad(
                    format!("studies[{i}].study_id"),
                    format!("must be >= 1, got {}", st.study_id),
                );
            } else if !seen.insert(st.study_id) {
                bad(
                    format!("studies[{i}].study_id"),
                    format!("study {} is named twice", st.study_id),
                );
            }
            let n = st.noise_rms_m_per_s2;
            if !(n.is_finite() && (0.0..=MAX_STUDY_NOISE_M_PER_S2).contains(&n)) {
                bad(
                    format!("studies[{i}].noise_rms_m_per_s2"),
                    format!("must be in [0, {MAX_STUDY_NOISE_M_PER_S2}], got {n}"),
                );
            }
        }
        if let Err(e) = self.floors.validate() {
            bad("floors".into(), e.to_string());
        }
        let fa = self.max_false_alarms_per_channel_km;
        if !(fa.is_finite() && fa >= 0.0) {
            bad(
                "max_false_alarms_per_channel_km".into(),
                format!("must be finite and >= 0, got {fa}"),
            );
        }
        out
    }

    /// Training settings of this definition: the defaults with its budget and floors.
    pub fn train_params(&self) -> TrainParams {
        TrainParams {
            floors: self.floors,
            max_false_alarms_per_channel_km: self.max_false_alarms_per_channel_km,
            ..TrainParams::default()
        }
    }

    /// Channel settings of this definition: the defaults with its floors.
    pub fn channel_params(&self) -> ChannelParams {
        ChannelParams {
            floors: self.floors,
            ..ChannelParams::default()
        }
    }
}

fn campaign_has_defects(c: &synth::Campaign) -> bool {
    !c.squats.is_empty()
        || c.random_squats.as_ref().is_some_and(|r| r.count > 0)
        || !c.joints.is_empty()
        || !c.welds.is_empty()
}

/// A trip as the detector reads it: parsed ground truth and layout, and every channel.
#[derive(Debug, Clone)]
pub struct LabelledTrip {
    /// Geometry.
    pub layout: TripLayout,
    /// Ground truth.
    pub defects: Vec<Defect>,
    /// Where plain track is known.
    pub plain: PlainTrack,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
}

/// A generated `synth` run parsed as an uploaded trip would be, with its channels.
pub fn parse_run(run: synth::RunBundle) -> Result<(LabelledTrip, Vec<Vec<f32>>), DetectError> {
    let bad =
        |what: &str, e: String| DetectError::Dataset(format!("run `{}`: {what}: {e}", run.name));
    let mut warnings = Vec::new();
    let trip = bundle::parse_trip(&run.trip_json, &mut warnings)
        .map_err(|e| bad("trip.json", format!("{e:?}")))?;
    let fixes = bundle::parse_positions(run.position_csv.as_bytes(), &mut warnings)
        .map_err(|e| bad("position.csv", format!("{e:?}")))?;
    let defects = bundle::parse_defects(run.defects_csv.as_bytes(), &mut warnings)
        .map_err(|e| bad("defects.csv", format!("{e:?}")))?;
    let fs = f64::from(run.sample_rate_hz);
    #[allow(clippy::cast_precision_loss)]
    let duration = run.channels.first().map_or(0, Vec::len) as f64 / fs;
    let layout = TripLayout::new(
        &trip,
        &fixes,
        duration,
        bundle::trajectory::SmoothingParams::default(),
    )?;
    Ok((LabelledTrip::generated(layout, defects, fs), run.channels))
}

impl TrainingSet {
    /// Adds every vertical channel of `trip`, whose samples `channel(i)` gives for
    /// channel `i`.
    pub fn add_trip<'x>(
        &mut self,
        trip: &LabelledTrip,
        screen: ScreenParams,
        params: &ChannelParams,
        channel: &mut dyn FnMut(usize) -> Result<std::borrow::Cow<'x, [f32]>, DetectError>,
    ) -> Result<(), DetectError> {
        let s = Screen::new(trip.sample_rate_hz, screen)?;
        let ex = PatchExtractor::new(trip.sample_rate_hz)?;
        for ch in trip.layout.vertical_channels() {
            let x = channel(ch)?;
            self.add_channel(
                &trip.layout,
                ch,
                &x,
                &trip.defects,
                &trip.plain,
                &s,
                &ex,
                params,
            )?;
        }
        Ok(())
    }
}

impl TrainingSet {
    /// Generates run `run` of campaign `g` (number `campaign` in its dataset) and adds
    /// its patches. `cancel` stops the generation.
    #[allow(clippy::too_many_arguments)]
    pub fn add_campaign_run(
        &mut self,
        g: &synth::Generator,
        campaign: usize,
        run: usize,
        green: &dyn synth::GreenSource,
        cancel: &(dyn Fn() -> bool + Sync),
        screen: ScreenParams,
        params: &ChannelParams,
    ) -> Result<(), DetectError> {
        let bundle = g.generate_run(run, green, cancel).map_err(|e| match e {
            synth::SynthError::Cancelled => DetectError::Cancelled,
            e => DetectError::Dataset(format!("campaigns[{campaign}] run {run}: {e}")),
        })?;
        let (trip, channels) = parse_run(bundle)?;
        let mut next = |ch: usize| {
            channels
                .get(ch)
                .map(|x| std::borrow::Cow::Borrowed(x.as_slice()))
                .ok_or(DetectError::Dataset(format!(
                    "campaigns[{campaign}] run {run}: channel {ch} missing"
                )))
        };
        self.add_trip(&trip, screen, params, &mut next)
    }
}

impl TrainingSet {
    /// Adds the labelled patches of a study case's passage (`simulated`), recorded
    /// with `noise`.
    pub fn add_simulated_passage(
        &mut self,
        p: &crate::simulated::SimulatedPassage<'_>,
        noise: crate::simulated::SensorNoise,
        screen: ScreenParams,
        params: &ChannelParams,
    ) -> Result<(), DetectError> {
        let (trip, x) = crate::simulated::labelled_trip(p, noise, params)?;
        let mut channel = |_: usize| Ok(std::borrow::Cow::Borrowed(x.as_slice()));
        self.add_trip(&trip, screen, params, &mut channel)
    }
}

/// An engineer's verdict on a defect site: labelled data beyond `defects.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteVerdict {
    /// The site.
    pub site_id: i64,
    /// Line.
    pub line: String,
    /// Rail.
    pub rail: bundle::Rail,
    /// Position, m.
    pub chainage_m: f64,
    /// What the site was called.
    pub kind: Class,
    /// Confirmed (a defect of that kind) or rejected (plain track).
    pub confirmed: bool,
}

/// What [`LabelledTrip::apply_verdicts`] changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct VerdictsApplied {
    /// Confirmed sites added as known defects.
    pub confirmed_added: usize,
    /// Known defects removed by a rejection.
    pub defects_rejected: usize,
    /// Rejected sites that label plain track.
    pub rejected: usize,
}

fn kind_of(c: Class) -> Option<bundle::DefectKind> {
    match c {
        Class::Squat => Some(bundle::DefectKind::Squat),
        Class::InsulatedJoint => Some(bundle::DefectKind::InsulatedJoint),
        Class::Weld => Some(bundle::DefectKind::Weld),
        Class::None => None,
    }
}

impl LabelledTrip {
    /// A generated recording's: its ground truth lists every defect, so plain track
    /// is anywhere away from them.
    pub fn generated(layout: TripLayout, defects: Vec<Defect>, sample_rate_hz: f64) -> Self {
        Self {
            layout,
            defects,
            plain: PlainTrack::AwayFromDefects,
            sample_rate_hz,
        }
    }

    /// Engineers' verdicts override the ground truth within ±`tolerance_m`: a confirmed
    /// site is a known defect of its kind (added when `defects.csv` has none there); a
    /// rejected one is plain track (a `defects.csv` row there is dropped, and its
    /// candidates are `none` patches even when the ground truth is otherwise unknown).
    pub fn apply_verdicts(
        &mut self,
        verdicts: &[SiteVerdict],
        tolerance_m: f64,
    ) -> VerdictsApplied {
        let mut applied = VerdictsApplied::default();
        let near = |d: &Defect, v: &SiteVerdict| {
            d.line == v.line
                && d.rail == v.rail
                && (d.chainage_m - v.chainage_m).abs() <= tolerance_m
        };
        for v in verdicts {
            if v.confirmed {
                let Some(kind) = kind_of(v.kind) else {
                    continue;
                };
                if !self.defects.iter().any(|d| near(d, v)) {
                    self.defects.push(Defect {
                        id: format!("site-{}", v.site_id),
                        line: v.line.clone(),
                        chainage_m: v.chainage_m,
                        rail: v.rail,
                        kind,
                        severity: None,
                        depth_m: None,
                        length_m: None,
                        width_m: None,
                    });
                    applied.confirmed_added += 1;
                }
            } else {
                let before = self.defects.len();
                self.defects.retain(|d| !near(d, v));
                applied.defects_rejected += before - self.defects.len();
                if let PlainTrack::Near(places) = &mut self.plain {
                    places.push((v.line.clone(), v.rail, v.chainage_m));
                }
                applied.rejected += 1;
            }
        }
        applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{selected_rows, train};
    use rand::{Rng, SeedableRng};

    /// `n` rows of `d` features, a third squats (their first 20 features raised), the
    /// rest `none`, in groups of 7 rows; feature 0 of row `i` is `i` so rows can be
    /// told apart.
    fn rows(n: usize, d: usize) -> Vec<(Vec<f32>, Class, u64)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        (0..n)
            .map(|i| {
                let class = if i % 3 == 0 {
                    Class::Squat
                } else {
                    Class::None
                };
                let mut f: Vec<f32> = (0..d).map(|_| rng.random::<f32>() - 0.5).collect();
                if class == Class::Squat {
                    f.iter_mut().take(20).for_each(|v| *v += 0.8);
                }
                #[allow(clippy::cast_precision_loss)]
                {
                    f[0] = i as f32;
                }
                (f, class, mix((i / 7) as u64))
            })
            .collect()
    }

    fn filled(mut set: TrainingSet, rows: &[(Vec<f32>, Class, u64)]) -> TrainingSet {
        for (f, class, group) in rows {
            set.push(&Row {
                features: f,
                class: *class,
                group: *group,
                peak_m_per_s2: 50.0,
                speed_m_per_s: 20.0,
                squat_size_m: None,
            });
        }
        set.remove_displaced();
        set.none_channel_km = 10.0;
        set
    }

    /// Truth: `train::selected_rows` on the set that kept every row. A capped set
    /// holds exactly those rows in their order (each row's values intact), for caps of
    /// none, one, some, all and more than all `none` rows, with the screened count.
    #[test]
    fn a_capped_set_keeps_the_none_rows_training_would_choose() {
        let input = rows(900, 3);
        let full = filled(TrainingSet::new(), &input);
        assert_eq!(full.rows_per_class()[Class::None.index()], 600);
        for cap in [0, 1, 37, 599, 600, 5000] {
            let capped = filled(TrainingSet::with_none_cap(cap), &input);
            let (mut want, fraction) = selected_rows(&full.dataset(), cap.max(1));
            if cap == 0 {
                want.retain(|&r| input[r].1 != Class::None);
            }
            let got: Vec<usize> = capped.features.chunks(3).map(|f| f[0] as usize).collect();
            assert_eq!(got, want, "cap {cap}");
            for (i, &r) in got.iter().enumerate() {
                assert_eq!(capped.row_ids[i], r as u64);
                assert_eq!(&capped.features[3 * i..3 * i + 3], &input[r].0[..]);
                assert_eq!(
                    (capped.labels[i], capped.groups[i]),
                    (input[r].1, input[r].2)
                );
            }
            assert_eq!(capped.none_rows_screened(), 600);
            assert_eq!(capped.rows_per_class()[Class::None.index()], cap.min(600));
            if cap > 0 {
                let (_, capped_fraction) = selected_rows(&capped.dataset(), cap);
                assert_eq!(capped_fraction.to_bits(), fraction.to_bits(), "cap {cap}");
            }
        }
    }

    /// Truth: the model trained on every row. Trained on the capped set, it is the
    /// same to the bit (coefficients, threshold, the report's search).
    #[test]
    fn training_on_a_capped_set_gives_the_model_of_every_row() {
        let d = FeatureDef::CURRENT.len();
        let input = rows(360, d);
        let params = TrainParams {
            max_none_patches: 90,
            max_search_none_patches: 50,
            lambdas: vec![1.0, 0.1],
            ..TrainParams::default()
        }
        .validate()
        .expect("valid");
        let full = filled(TrainingSet::new(), &input);
        let capped = filled(TrainingSet::with_none_cap(90), &input);
        assert!(capped.labels.len() < full.labels.len());
        let (a, ra) = train(&full.dataset(), &params, &|_| true).expect("trains");
        let (b, rb) = train(&capped.dataset(), &params, &|_| true).expect("trains");
        assert_eq!(a, b);
        assert_eq!(ra, rb);
    }

    /// A dataset of studies alone is not empty; each study field is checked and named.
    #[test]
    fn the_studies_of_a_dataset_are_checked_field_by_field() {
        let def = |studies: serde_json::Value| -> DatasetDef {
            serde_json::from_value(serde_json::json!({
                "format": DATASET_FORMAT, "name": "s", "studies": studies
            }))
            .expect("definition")
        };
        let ok = def(serde_json::json!([{"study_id": 4}]));
        assert!(ok.issues().is_empty(), "{:?}", ok.issues());
        assert_eq!(
            ok.studies[0].noise_rms_m_per_s2.to_bits(),
            0.3f64.to_bits(),
            "synth's recorder"
        );
        let bad = def(serde_json::json!([
            {"study_id": 4}, {"study_id": 4}, {"study_id": 0},
            {"study_id": 5, "noise_rms_m_per_s2": 31.0}
        ]));
        let fields: Vec<String> = bad.issues().into_iter().map(|i| i.field).collect();
        assert_eq!(
            fields,
            [
                "studies[1].study_id",
                "studies[2].study_id",
                "studies[3].noise_rms_m_per_s2"
            ],
        );
        assert!(
            serde_json::from_value::<DatasetDef>(serde_json::json!({
                "format": DATASET_FORMAT, "name": "s", "studies": [{"study_id": 4, "noise": 1}]
            }))
            .is_err(),
            "unknown fields are refused"
        );
    }
}
