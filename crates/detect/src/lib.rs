//! `detect`: the defect detector of `shared/spec/detection.md`, as a pure library.
//!
//! Values in, values out: no I/O, SQL or async. Long computations take a
//! `keep_going` hook (returning `false` cancels) instead of a runtime.
//!
//! - [`candidates`]: the screen, peaks of the high-passed ABA with non-maximum
//!   suppression over ±0.5 m of rail, exact when a channel is screened in chunks.
//! - [`features`]: the 93 × 29 dB spectrogram patch around a candidate, speed-robust
//!   (defined in time, identical to the seed's 1 mm patch at 80 km/h).
//! - [`layout`]: a trip's channels on the line: speed, place under an axle, passages
//!   over known defects.
//! - [`channel`]: one channel's labelled patches, detections, and the fusion of the
//!   two axles of a rail.
//! - [`dataset`]: labelled patches of many trips as training columns, with the groups
//!   of the cross-validation.
//! - [`detector`]: the deployable artefact (model and settings) and a trip processed
//!   in windows of bounded size.
//! - [`evaluate`]: the evaluation protocol: hit rates per severity and speed band,
//!   confusion, false alarms per channel-km.
//! - [`lbfgs`]: the optimiser, limited-memory BFGS with a strong-Wolfe line search.
//! - [`logistic`]: multinomial logistic regression over [`Class`]: standardisation,
//!   L2-penalised class-weighted loss, the fitted [`logistic::Model`] and its decision.
//! - [`sites`]: detections of all trips clustered into defect sites.
//! - [`size`]: a squat's depth and length from its signature (ridge regression), with
//!   the estimate's uncertainty.
//! - [`train`]: grouped cross-validation of the penalty, out-of-fold probabilities and
//!   the decision threshold for a target false-alarm rate.

pub mod candidates;
pub mod channel;
pub mod dataset;
pub mod detector;
pub mod evaluate;
pub mod features;
pub mod layout;
pub mod lbfgs;
pub mod leave_out;
pub mod logistic;
pub mod simulated;
pub mod sites;
pub mod size;
pub mod train;

use serde::{Deserialize, Serialize};

/// What a patch shows. The order is the model's class index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Class {
    /// Plain track: roughness, noise, nothing to report.
    None,
    /// Rolling-contact-fatigue squat.
    Squat,
    /// Insulated rail joint.
    InsulatedJoint,
    /// Rail weld.
    Weld,
}

impl Class {
    /// Every class, in index order.
    pub const ALL: [Self; 4] = [Self::None, Self::Squat, Self::InsulatedJoint, Self::Weld];
    /// Number of classes.
    pub const COUNT: usize = Self::ALL.len();

    /// Index in [`Class::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The name used in files and the API.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Squat => "squat",
            Self::InsulatedJoint => "insulated_joint",
            Self::Weld => "weld",
        }
    }
}

/// Errors of this crate; every variant names what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DetectError {
    /// A parameter is out of range.
    #[error("invalid parameter `{field}`: {reason}")]
    InvalidParam {
        /// The offending field.
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// A buffer or vector has the wrong length.
    #[error("`{what}` has length {got}, expected {expected}")]
    Dimension {
        /// Which value.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length required.
        expected: usize,
    },
    /// A computed or given value is NaN or infinite.
    #[error("{what} is not finite")]
    NonFinite {
        /// Which value.
        what: &'static str,
    },
    /// A signal sample is NaN or infinite.
    #[error("sample {index} is not finite")]
    NonFiniteSample {
        /// Index of the first offending sample.
        index: usize,
    },
    /// A patch centre without enough signal around it.
    #[error("a patch centred at {centre_s} s needs {needed_s} s of signal on each side")]
    OutOfRange {
        /// The requested centre, s after the first sample.
        centre_s: f64,
        /// Signal needed on each side, s.
        needed_s: f64,
    },
    /// Training data that cannot make a model.
    #[error("training data: {0}")]
    Dataset(String),
    /// An error of the `signal` crate (a bug if it happens: parameters are constants).
    #[error("signal: {0}")]
    Signal(String),
    /// The caller's hook asked to stop.
    #[error("cancelled")]
    Cancelled,
}
