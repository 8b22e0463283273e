//! Leave-one-defect-out, the seed's test of its classifier (`spec/detection.md`,
//! evaluation protocol): for each named defect, every one of its passages is removed
//! from the training rows, the standardisation included; the model is refitted at the
//! trained penalty, warm-started from the trained model and to the final fit's
//! tolerance; the held-out passages are then classified with the trained threshold.
//!
//! Only the classifier is tested: the passages' patches are called as they are,
//! without the detector's peak floors or fusion.

use serde::Serialize;

use crate::logistic::{self, Model};
use crate::train::{Dataset, Prepared, ValidTrainParams, predict_rows, selected_rows};
use crate::{Class, DetectError};

/// One defect held out: its class and how its passages were called.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeldOut {
    /// The defect's group (`Dataset::groups`).
    pub group: u64,
    /// Its class.
    pub class: Class,
    /// Its passages called each class, in [`Class::ALL`] order.
    pub called: [usize; Class::COUNT],
}

impl HeldOut {
    /// Passages called the defect's own class, and all of them.
    pub fn hits(&self) -> (usize, usize) {
        (self.called[self.class.index()], self.called.iter().sum())
    }
}

/// Holds out each of `groups` in turn (groups without defect rows are skipped) from the
/// rows `model` was trained on (`train::train` with `params`); `keep_going(done)` after
/// each defect, `false` cancels.
pub fn leave_one_defect_out(
    data: &Dataset<'_>,
    params: &ValidTrainParams,
    model: &Model,
    groups: &[u64],
    keep_going: &dyn Fn(usize) -> bool,
) -> Result<Vec<HeldOut>, DetectError> {
    let d = data.feature.len();
    let (rows, _) = selected_rows(data, params.max_none_patches);
    let warm: Vec<f64> = model
        .coefficients
        .iter()
        .map(|&w| f64::from(w))
        .chain(model.intercepts.iter().copied())
        .collect();
    let mut out = Vec::new();
    for &g in groups {
        let (held, kept): (Vec<usize>, Vec<usize>) =
            rows.iter().partition(|&&r| data.groups[r] == g);
        let Some(&first) = held.iter().find(|&&r| data.labels[r] != Class::None) else {
            continue;
        };
        let prepared = Prepared::new(data, &kept);
        let fit = prepared.fit(
            d,
            model.lambda,
            Some((&model.classes, &warm)),
            params.optimiser,
            &|_| true,
        )?;
        let mut called = [0usize; Class::COUNT];
        for p in predict_rows(data, &held, &prepared.standardiser, &fit) {
            called[logistic::decide(&Class::ALL, p.to_vec(), model.threshold)
                .class
                .index()] += 1;
        }
        out.push(HeldOut {
            group: g,
            class: data.labels[first],
            called,
        });
        if !keep_going(out.len()) {
            return Err(DetectError::Cancelled);
        }
    }
    Ok(out)
}
