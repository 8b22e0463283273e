//! One channel's patches: labelled ones for training, classified ones for detection,
//! and the fusion of the two axles of a rail.
//!
//! **Labels.** Every passage of a known defect (`layout::TripLayout::passages`) gives
//! one patch, centred on the largest high-passed sample within ±`passage_radius_m`
//! of it, whatever its level, labelled with the defect's kind. Every screen
//! candidate farther than `exclusion_radius_m` from every known defect of the rail
//! gives a `none` patch; candidates in between are left out (their label is
//! uncertain) and so are defects of kind `other`. A trip without complete ground truth
//! (measured, with engineers' verdicts only) gives `none` patches only where plain
//! track is known ([`PlainTrack::Near`]).
//!
//! **Detections.** Every candidate is classified; a detection is a candidate called
//! a defect whose peak reaches the floor of the class called ([`PeakFloors`]): the
//! seed's 40 m/s² for squats, and a lower one for joints and welds, whose dips and
//! crowns ring the wheelset less (in `synth` campaigns 81 % of the joint passages peak
//! below 40 m/s²) and which are track features to map, not a false-alarm risk to cut.
//!
//! **Fusion.** A rail is passed by both axles of the bogie on that side. A detection
//! with a detection of the same class on another axle of the same rail within
//! ±`fusion_radius_m` is `confirmed`; one seen by one axle only is kept, unconfirmed.

use bundle::{Defect, DefectKind};
use serde::{Deserialize, Serialize};

use crate::candidates::{Candidate, Screen};
use crate::features::{N_FEATURES, PatchExtractor, SignalPatches, half_span_s};
use crate::layout::{Place, TripLayout};
use crate::logistic::Model;
use crate::size::{SizeEstimate, SizeModel};
use crate::{Class, DetectError};

/// The class a known defect's patches are labelled with; `None` for `other`.
pub fn class_of(kind: DefectKind) -> Option<Class> {
    match kind {
        DefectKind::Squat => Some(Class::Squat),
        DefectKind::InsulatedJoint => Some(Class::InsulatedJoint),
        DefectKind::Weld => Some(Class::Weld),
        DefectKind::Other => None,
    }
}

/// The post-filter: the peak of the high-passed ABA a detection needs, by class.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PeakFloors {
    /// For squats, m/s² (the seed's 40).
    pub squat_m_per_s2: f64,
    /// For insulated joints and welds, m/s².
    pub track_feature_m_per_s2: f64,
}

impl Default for PeakFloors {
    /// 40 m/s² for squats; 8 m/s² (the screen's quiet-track threshold) for joints and
    /// welds.
    fn default() -> Self {
        Self {
            squat_m_per_s2: 40.0,
            track_feature_m_per_s2: 8.0,
        }
    }
}

impl PeakFloors {
    /// The floor of a class called (`none` is never reported).
    pub fn of(&self, class: Class) -> f64 {
        match class {
            Class::Squat => self.squat_m_per_s2,
            Class::InsulatedJoint | Class::Weld => self.track_feature_m_per_s2,
            Class::None => f64::INFINITY,
        }
    }

    /// The lowest floor: candidates below it are not worth classifying.
    pub fn lowest(&self) -> f64 {
        self.squat_m_per_s2.min(self.track_feature_m_per_s2)
    }

    /// Both floors finite and `>= 0`.
    pub fn validate(self) -> Result<Self, DetectError> {
        for (field, v) in [
            ("floors.squat_m_per_s2", self.squat_m_per_s2),
            ("floors.track_feature_m_per_s2", self.track_feature_m_per_s2),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(DetectError::InvalidParam {
                    field,
                    reason: format!("must be finite and >= 0, got {v}"),
                });
            }
        }
        Ok(self)
    }
}

/// Unchecked labelling and detection settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelParams {
    /// A passage's patch is centred on the peak within ± this, m.
    pub passage_radius_m: f64,
    /// `none` patches keep at least this far from any known defect, m.
    pub exclusion_radius_m: f64,
    /// Detections below their class's floor are discarded.
    pub floors: PeakFloors,
    /// The two axles of a rail confirm each other within ± this, m.
    pub fusion_radius_m: f64,
    /// An insulated joint's partner in the other rail is looked for within ± this, m.
    #[serde(default = "default_joint_pair_radius_m")]
    pub joint_pair_radius_m: f64,
    /// An insulated joint seen in one rail only needs this defect score (`1 − P(none)`).
    #[serde(default = "default_unpaired_joint_min_score")]
    pub unpaired_joint_min_score: f64,
    /// A weld detection with a joint detection in the other rail within
    /// ±`joint_pair_radius_m` is that joint's other rail: it becomes a joint.
    #[serde(default = "default_welds_opposite_joints")]
    pub welds_opposite_joints_are_joints: bool,
}

fn default_welds_opposite_joints() -> bool {
    true
}

fn default_joint_pair_radius_m() -> f64 {
    1.0
}

fn default_unpaired_joint_min_score() -> f64 {
    0.9
}

impl Default for ChannelParams {
    /// ±0.5 m (the hit tolerance), 2 m, the default floors, ±0.5 m; joints paired
    /// within ±1 m, 0.9 for one seen in one rail.
    fn default() -> Self {
        Self {
            passage_radius_m: 0.5,
            exclusion_radius_m: 2.0,
            floors: PeakFloors::default(),
            fusion_radius_m: 0.5,
            joint_pair_radius_m: default_joint_pair_radius_m(),
            unpaired_joint_min_score: default_unpaired_joint_min_score(),
            welds_opposite_joints_are_joints: default_welds_opposite_joints(),
        }
    }
}

impl ChannelParams {
    /// Every field checked.
    pub fn validate(self) -> Result<Self, DetectError> {
        for (field, v) in [
            ("passage_radius_m", self.passage_radius_m),
            ("exclusion_radius_m", self.exclusion_radius_m),
            ("fusion_radius_m", self.fusion_radius_m),
            ("joint_pair_radius_m", self.joint_pair_radius_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(DetectError::InvalidParam {
                    field,
                    reason: format!("must be finite and >= 0, got {v}"),
                });
            }
        }
        if !(0.0..=1.0).contains(&self.unpaired_joint_min_score) {
            return Err(DetectError::InvalidParam {
                field: "unpaired_joint_min_score",
                reason: format!("must be in [0, 1], got {}", self.unpaired_joint_min_score),
            });
        }
        self.floors.validate()?;
        Ok(self)
    }
}

/// A training patch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelledPatch {
    /// Its label.
    pub class: Class,
    /// The channel it comes from.
    pub channel: usize,
    /// The known defect (index in the ground truth), for labelled defects.
    pub defect: Option<usize>,
    /// Patch centre, s.
    pub t_s: f64,
    /// Vehicle speed there, m/s.
    pub speed_m_per_s: f64,
    /// Peak of the high-passed ABA there, m/s².
    pub peak_m_per_s2: f32,
    /// rms of the high-passed ABA around it, m/s².
    pub background_rms_m_per_s2: f32,
    /// Where it is.
    pub place: Place,
    /// The feature values (`features::N_FEATURES`).
    pub features: Vec<f32>,
}

/// A classified candidate reported as a defect.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Detection {
    /// The channel.
    pub channel: usize,
    /// Candidate sample index.
    pub sample: u64,
    /// Candidate time, s.
    pub t_s: f64,
    /// Where it is.
    pub place: Place,
    /// Vehicle speed, m/s.
    pub speed_m_per_s: f64,
    /// The class called (never `none`).
    pub class: Class,
    /// `P(class)`.
    pub probability: f64,
    /// `1 − P(none)`.
    pub defect_score: f64,
    /// Peak of the high-passed ABA, m/s².
    pub peak_m_per_s2: f32,
    /// Seen by another axle on the same rail too (see the module docs).
    pub confirmed: bool,
    /// For a squat, its estimated size (when the detector has a size model).
    pub size: Option<SizeEstimate>,
}

/// Patch at candidate `c` from the signal's samples (`None` too near its ends).
fn patch_at(
    patches: &mut SignalPatches<'_>,
    c: &Candidate,
) -> Result<Option<Vec<f32>>, DetectError> {
    let mut out = vec![0.0; N_FEATURES];
    match patches.patch_at_sample(c.sample, &mut out) {
        Ok(()) => Ok(Some(out)),
        // Too close to the recording's ends for a patch.
        Err(DetectError::OutOfRange { .. }) => Ok(None),
        Err(e) => Err(e),
    }
}

/// Samples of ± `metres` at speed `v`.
fn samples_for(metres: f64, v: f64, fs: f64) -> u64 {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let n = (metres / v.max(0.1) * fs).ceil() as u64;
    n
}

/// Where a trip's plain track is known.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum PlainTrack {
    /// The ground truth is complete (a `defects.csv`): every candidate away from its
    /// defects is plain track.
    #[default]
    AwayFromDefects,
    /// Only at these places (e.g. sites an engineer rejected): `(line, rail,
    /// chainage_m)`, within ±`exclusion_radius_m`.
    Near(Vec<(String, bundle::Rail, f64)>),
}

/// The labelled patches of channel `channel`, whose samples are all of `x`.
#[allow(clippy::too_many_arguments)]
pub fn labelled_patches(
    layout: &TripLayout,
    channel: usize,
    x: &[f32],
    defects: &[Defect],
    plain: &PlainTrack,
    screen: &Screen,
    extractor: &PatchExtractor,
    params: &ChannelParams,
) -> Result<Vec<LabelledPatch>, DetectError> {
    let fs = extractor.sample_rate_hz();
    let mut patches = extractor.over(x, 0);
    let mut out = Vec::new();
    for p in layout.passages(channel, defects) {
        let Some(class) = class_of(defects[p.defect].kind) else {
            continue;
        };
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let centre = (p.t_s * fs).round() as u64;
        let r = samples_for(params.passage_radius_m, p.speed_m_per_s, fs);
        // Only the passage's neighbourhood (plus the screen's context) is high-passed,
        // not the whole channel once per passage.
        let lo = centre.saturating_sub(r);
        let hi = centre + r + 1;
        let margin = screen.margin() as u64;
        let (a, b) = (
            usize::try_from(lo.saturating_sub(margin)).unwrap_or(0),
            usize::try_from(hi + margin)
                .unwrap_or(usize::MAX)
                .min(x.len()),
        );
        if a >= b {
            continue;
        }
        let Some(c) = screen.peak_in(&x[a..b], a as u64, lo..hi, p.speed_m_per_s) else {
            continue;
        };
        let (Some(features), Some(place)) =
            (patch_at(&mut patches, &c)?, layout.place(channel, c.t_s))
        else {
            continue;
        };
        out.push(LabelledPatch {
            class,
            channel,
            defect: Some(p.defect),
            t_s: c.t_s,
            speed_m_per_s: p.speed_m_per_s,
            peak_m_per_s2: c.peak_m_per_s2,
            background_rms_m_per_s2: c.background_rms_m_per_s2,
            place,
            features,
        });
    }
    let speed = |t: f64| layout.speed_at(t);
    for c in screen.scan(x, 0, 0..x.len() as u64, &speed) {
        let Some(place) = layout.place(channel, c.t_s) else {
            continue;
        };
        let near_defect = defects.iter().any(|d| {
            d.line == place.line
                && d.rail == place.rail
                && (d.chainage_m - place.chainage_m).abs() <= params.exclusion_radius_m
        });
        let known_plain = match plain {
            PlainTrack::AwayFromDefects => true,
            PlainTrack::Near(places) => places.iter().any(|(line, rail, chainage_m)| {
                *line == place.line
                    && *rail == place.rail
                    && (chainage_m - place.chainage_m).abs() <= params.exclusion_radius_m
            }),
        };
        if near_defect || !known_plain {
            continue;
        }
        let Some(features) = patch_at(&mut patches, &c)? else {
            continue;
        };
        out.push(LabelledPatch {
            class: Class::None,
            channel,
            defect: None,
            t_s: c.t_s,
            speed_m_per_s: layout.speed_at(c.t_s).unwrap_or(0.0),
            peak_m_per_s2: c.peak_m_per_s2,
            background_rms_m_per_s2: c.background_rms_m_per_s2,
            place,
            features,
        });
    }
    Ok(out)
}

/// The detections among the candidates of a chunk of channel `channel`: samples `x`
/// from absolute index `x_start`, candidates owned in `own` (see [`Screen::scan`]).
#[allow(clippy::too_many_arguments)]
pub fn detect_chunk(
    layout: &TripLayout,
    channel: usize,
    x: &[f32],
    x_start: u64,
    own: std::ops::Range<u64>,
    screen: &Screen,
    extractor: &PatchExtractor,
    model: &Model,
    size: Option<&SizeModel>,
    params: &ChannelParams,
) -> Result<Vec<Detection>, DetectError> {
    let mut patches = extractor.over(x, x_start);
    let mut work = Vec::new();
    let speed = |t: f64| layout.speed_at(t);
    let mut out = Vec::new();
    for c in screen.scan(x, x_start, own, &speed) {
        let peak = f64::from(c.peak_m_per_s2);
        if peak < params.floors.lowest() {
            continue;
        }
        let Some(place) = layout.place(channel, c.t_s) else {
            continue;
        };
        let Some(features) = patch_at(&mut patches, &c)? else {
            continue;
        };
        let d = model.decide(&features, &mut work);
        if d.class == Class::None || peak < params.floors.of(d.class) {
            continue;
        }
        let speed_m_per_s = layout.speed_at(c.t_s).unwrap_or(0.0);
        let size = match (d.class, size) {
            (Class::Squat, Some(s)) => Some(s.estimate(&features, speed_m_per_s, peak, &mut work)),
            _ => None,
        };
        out.push(Detection {
            channel,
            sample: c.sample,
            t_s: c.t_s,
            place,
            speed_m_per_s,
            class: d.class,
            probability: d.probability,
            defect_score: d.defect_score,
            peak_m_per_s2: c.peak_m_per_s2,
            confirmed: false,
            size,
        });
    }
    Ok(out)
}

/// Context a chunk needs on each side for [`detect_chunk`], samples: the patch's half
/// span, whose kernel allowance the reach check replaces by `taps + 2` samples (2 to 3
/// more than the kernel's half width).
pub fn chunk_margin(screen: &Screen, extractor: &PatchExtractor) -> usize {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let patch = (half_span_s() * extractor.sample_rate_hz()).ceil() as usize + 3;
    screen.margin().max(patch)
}

/// For each of `detections`, whether another one among `among` lies on the same line
/// within ±`radius_m` of it and `partners` holds for the two (in chainage order).
fn has_partner(
    detections: &[Detection],
    mut among: Vec<usize>,
    radius_m: f64,
    partners: impl Fn(&Detection, &Detection) -> bool,
) -> Vec<bool> {
    among.sort_by(|&a, &b| {
        let (x, y) = (&detections[a].place, &detections[b].place);
        x.line
            .cmp(&y.line)
            .then(x.chainage_m.total_cmp(&y.chainage_m))
    });
    let mut found = vec![false; detections.len()];
    for (k, &i) in among.iter().enumerate() {
        for &j in &among[k + 1..] {
            let (a, b) = (&detections[i], &detections[j]);
            if a.place.line != b.place.line || b.place.chainage_m - a.place.chainage_m > radius_m {
                break;
            }
            if partners(a, b) {
                found[i] = true;
                found[j] = true;
            }
        }
    }
    found
}

/// Marks detections confirmed by another axle of the same rail (module docs).
/// `axle_of(channel)` gives the channel's axle number.
pub fn fuse(detections: &mut [Detection], axle_of: &dyn Fn(usize) -> u32, radius_m: f64) {
    let confirmed = has_partner(
        detections,
        (0..detections.len()).collect(),
        radius_m,
        |a, b| {
            a.place.rail == b.place.rail
                && a.class == b.class
                && axle_of(a.channel) != axle_of(b.channel)
        },
    );
    for (d, c) in detections.iter_mut().zip(confirmed) {
        d.confirmed = c;
    }
}

/// Calls a joint each weld detection that has a joint detection in the other rail of
/// the same line within ±`radius_m`: the two rails of a track circuit are insulated
/// at one place, while a weld is in one rail. Its `probability` becomes its defect
/// score (`1 − P(none)`): the class is the pair's, the evidence of a defect its own.
pub fn relabel_welds_opposite_joints(detections: &mut [Detection], radius_m: f64) {
    let pairs_of_kinds: Vec<usize> = (0..detections.len())
        .filter(|&i| matches!(detections[i].class, Class::Weld | Class::InsulatedJoint))
        .collect();
    let opposite = has_partner(detections, pairs_of_kinds, radius_m, |a, b| {
        a.place.rail != b.place.rail && a.class != b.class
    });
    for (d, o) in detections.iter_mut().zip(opposite) {
        if o && d.class == Class::Weld {
            d.class = Class::InsulatedJoint;
            d.probability = d.defect_score;
        }
    }
}

/// Drops the insulated-joint detections seen in one rail only whose defect score is
/// below `min_score`. An insulated joint cuts both rails of a track circuit at one
/// place, so a true one is heard by the channels of both rails; a lone weak "joint"
/// is most often a roughness peak near the floor. The partner is a joint detection
/// on the other rail of the same line within ±`radius_m`.
pub fn drop_unpaired_joints(detections: &mut Vec<Detection>, radius_m: f64, min_score: f64) {
    let joints: Vec<usize> = (0..detections.len())
        .filter(|&i| detections[i].class == Class::InsulatedJoint)
        .collect();
    let paired = has_partner(detections, joints, radius_m, |a, b| {
        a.place.rail != b.place.rail
    });
    let mut i = 0;
    detections.retain(|d| {
        let keep = d.class != Class::InsulatedJoint || paired[i] || d.defect_score >= min_score;
        i += 1;
        keep
    });
}
