//! The deployable detector: a fitted model with the screen and the channel settings it
//! was trained with, and how a trip is processed in bounded memory.
//!
//! A recording is read one window at a time per channel ([`chunk_windows`]): each
//! window owns a stretch of samples and carries the context on both sides that the
//! screen and the patches need ([`chunk_margin`]), so the detections of a channel in
//! windows are those of the whole channel (`candidates` is exact in chunks). The
//! detections of every channel are then fused across the axles of a rail
//! ([`Detector::finish`]).

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::DetectError;
use crate::candidates::{Screen, ScreenParams};
use crate::channel::{
    ChannelParams, Detection, chunk_margin, detect_chunk, drop_unpaired_joints, fuse,
    relabel_welds_opposite_joints,
};
use crate::dataset::TrainingSet;
use crate::features::PatchExtractor;
use crate::layout::TripLayout;
use crate::leave_out::{HeldOut, leave_one_defect_out};
use crate::logistic::Model;
use crate::size::{SizeModel, fit_size};
use crate::train::{Progress, TrainParams, TrainReport, train};

/// A model and the settings it reads its patches with: the artefact a model row
/// stores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detector {
    /// The classifier.
    pub model: Model,
    /// The candidate screen.
    pub screen: ScreenParams,
    /// Labelling, post-filter floors and fusion.
    pub channel: ChannelParams,
    /// A squat's depth and length from its patch; absent when the training data held
    /// too few squats of known size.
    #[serde(default)]
    pub size: Option<SizeModel>,
}

/// A window of one channel: samples `read` are loaded, candidates in `own` reported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkWindow {
    /// Samples to read, absolute indices.
    pub read: Range<u64>,
    /// Samples whose candidates this window reports; the windows' `own` ranges tile
    /// the recording.
    pub own: Range<u64>,
}

/// Samples a window owns, in seconds of recording: long against the screen's context
/// (2.5 s on each side at its lowest speed, which the window's read repeats), short
/// enough that a window of one channel is a few MB.
pub const WINDOW_S: f64 = 60.0;

/// The windows over `n_samples` owning `chunk` samples each (the last fewer), with
/// `margin` samples of context on each side where the recording has them.
pub fn chunk_windows(n_samples: u64, chunk: u64, margin: u64) -> impl Iterator<Item = ChunkWindow> {
    let chunk = chunk.max(1);
    (0..n_samples.div_ceil(chunk)).map(move |k| {
        let start = k * chunk;
        let end = (start + chunk).min(n_samples);
        ChunkWindow {
            read: start.saturating_sub(margin)..(end + margin).min(n_samples),
            own: start..end,
        }
    })
}

/// What a processed trip covers: where positions are known, and where not.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Coverage {
    /// Recording length, s.
    pub duration_s: f64,
    /// Positions known from here, s.
    pub covered_from_s: f64,
    /// … to here, s.
    pub covered_to_s: f64,
    /// Stretches of the recording without positions (not processed), s.
    pub uncovered_s: Vec<(f64, f64)>,
}

impl Coverage {
    /// The coverage of `layout`.
    pub fn of(layout: &TripLayout) -> Self {
        let duration_s = layout.duration_s();
        let (a, b) = layout.covered_s();
        let mut uncovered_s = Vec::new();
        if a > 0.0 {
            uncovered_s.push((0.0, a));
        }
        if b < duration_s {
            uncovered_s.push((b, duration_s));
        }
        Self {
            duration_s,
            covered_from_s: a,
            covered_to_s: b,
            uncovered_s,
        }
    }
}

/// A detector ready to run at one sample rate.
#[derive(Debug)]
pub struct Prepared<'a> {
    detector: &'a Detector,
    screen: Screen,
    extractor: PatchExtractor,
}

impl Detector {
    /// Every part checked: the model reads this build's patches, settings in range.
    pub fn validate(&self) -> Result<(), DetectError> {
        self.model.validate()?;
        self.model.reads_current_features()?;
        self.screen.validate()?;
        self.channel.validate()?;
        if let Some(s) = &self.size {
            s.validate(self.model.feature.len())?;
        }
        Ok(())
    }

    /// Fuses the detections of every channel of a trip across the axles of a rail,
    /// calls joints the welds opposite a joint, drops the weak insulated joints heard
    /// in one rail only, and orders them by time, then channel.
    pub fn finish(&self, layout: &TripLayout, mut detections: Vec<Detection>) -> Vec<Detection> {
        if self.channel.welds_opposite_joints_are_joints {
            relabel_welds_opposite_joints(&mut detections, self.channel.joint_pair_radius_m);
        }
        drop_unpaired_joints(
            &mut detections,
            self.channel.joint_pair_radius_m,
            self.channel.unpaired_joint_min_score,
        );
        let axles: Vec<u32> = layout.channels().iter().map(|c| c.axle).collect();
        fuse(
            &mut detections,
            &|c| axles.get(c).copied().unwrap_or(u32::MAX),
            self.channel.fusion_radius_m,
        );
        detections.sort_by(|a, b| a.t_s.total_cmp(&b.t_s).then(a.channel.cmp(&b.channel)));
        detections
    }

    /// The detector at `sample_rate_hz`.
    pub fn prepare(&self, sample_rate_hz: f64) -> Result<Prepared<'_>, DetectError> {
        Ok(Prepared {
            detector: self,
            screen: Screen::new(sample_rate_hz, self.screen)?,
            extractor: PatchExtractor::new(sample_rate_hz)?,
        })
    }
}

impl Prepared<'_> {
    /// Context a window needs on each side, samples.
    pub fn margin(&self) -> u64 {
        chunk_margin(&self.screen, &self.extractor) as u64
    }

    /// The detections of channel `channel` owned by `window`, from its samples `x`
    /// (`x.len()` = the window's `read` length).
    pub fn detect(
        &self,
        layout: &TripLayout,
        channel: usize,
        window: &ChunkWindow,
        x: &[f32],
    ) -> Result<Vec<Detection>, DetectError> {
        let expected = window.read.end - window.read.start;
        if x.len() as u64 != expected {
            return Err(DetectError::Dimension {
                what: "window samples",
                got: x.len(),
                expected: usize::try_from(expected).unwrap_or(usize::MAX),
            });
        }
        detect_chunk(
            layout,
            channel,
            x,
            window.read.start,
            window.own.clone(),
            &self.screen,
            &self.extractor,
            &self.detector.model,
            self.detector.size.as_ref(),
            &self.detector.channel,
        )
    }
}

impl Detector {
    /// Trains a detector on `set` with these screen and channel settings: the
    /// threshold is calibrated with the channel settings' floors, the ones it will
    /// apply. `keep_going` as in [`train`].
    pub fn train(
        set: &TrainingSet,
        screen: ScreenParams,
        channel: ChannelParams,
        params: &TrainParams,
        keep_going: &dyn Fn(Progress) -> bool,
    ) -> Result<(Self, TrainReport), DetectError> {
        let screen = screen.validate()?;
        let channel = channel.validate()?;
        let params = TrainParams {
            floors: channel.floors,
            ..params.clone()
        }
        .validate()?;
        let (model, report) = train(&set.dataset(), &params, keep_going)?;
        let size = match fit_size(&set.size_rows(), &|| {
            keep_going(Progress {
                fits_done: report.search.len() * report.folds,
                fits_total: report.search.len() * report.folds + 1,
                iteration: 0,
            })
        }) {
            Ok(s) => Some(s),
            Err(DetectError::Cancelled) => return Err(DetectError::Cancelled),
            // Too few squats of known size: the detector estimates none.
            Err(_) => None,
        };
        Ok((
            Self {
                model,
                screen,
                channel,
                size,
            },
            report,
        ))
    }

    /// Leave-one-defect-out (`leave_out`) over `groups` of `set`, for a detector
    /// [`Detector::train`] made from `set` with `params`.
    pub fn leave_one_defect_out(
        &self,
        set: &TrainingSet,
        params: &TrainParams,
        groups: &[u64],
        keep_going: &dyn Fn(usize) -> bool,
    ) -> Result<Vec<HeldOut>, DetectError> {
        let params = TrainParams {
            floors: self.channel.floors,
            ..params.clone()
        }
        .validate()?;
        leave_one_defect_out(&set.dataset(), &params, &self.model, groups, keep_going)
    }
}
