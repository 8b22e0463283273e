//! Training: the penalty by grouped cross-validation, the threshold from
//! out-of-fold probabilities, then the fit on every row.
//!
//! 1. **Folds.** Rows are grouped (a defect's passages, or a stretch of plain
//!    track, form one group) and whole groups are dealt to `folds` folds, class by
//!    class, in an order mixed from the group id: a group never straddles folds, and
//!    each fold gets about `1/folds` of each class's groups.
//! 2. **Penalty.** For each fold, the model is fitted on the other folds (with their
//!    own standardisation) for every `λ` of the grid, from the largest down, each fit
//!    warm-started from the previous one. The score is the held-out class-balanced
//!    log-loss, `−Σ_c (1/K) mean_{i∈c} log P(c | x_i)`; the `λ` with the lowest mean
//!    over the folds is chosen.
//! 3. **Threshold.** On the out-of-fold probabilities at that `λ`, the defect score
//!    `1 − P(none)` of the `none` rows is ranked; the threshold is the lowest at
//!    which at most `max_false_alarm_fraction` of them score above it, and never
//!    below 1/2 (a patch is never called a defect while `none` is more probable).
//! 4. **Model.** Standardisation and fit on every row at the chosen `λ`.

use serde::Serialize;

use crate::features::FeatureDef;
use crate::lbfgs::{self, LbfgsParams, LbfgsReport, ValidLbfgsParams};
use crate::logistic::{self, Design, Loss, Model, Standardiser};
use crate::{Class, DetectError};

/// Labelled patches: `features` row-major (`labels.len()` rows of `feature.len()`).
#[derive(Debug, Clone, Copy)]
pub struct Dataset<'a> {
    /// What a row holds (the patch definition, or another for tests and studies).
    pub feature: FeatureDef,
    /// Row-major features.
    pub features: &'a [f32],
    /// One label per row.
    pub labels: &'a [Class],
    /// One group per row: rows of one group stay in one fold.
    pub groups: &'a [u64],
}

/// Unchecked training settings; [`TrainParams::validate`] checks them.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainParams {
    /// Penalties `λ` to cross-validate (each finite, `> 0`).
    pub lambdas: Vec<f64>,
    /// Folds of the cross-validation, `>= 2`.
    pub folds: usize,
    /// Optimiser settings of every fit.
    pub optimiser: LbfgsParams,
    /// Target fraction of `none` patches called defects, in `[0, 1)`.
    pub max_false_alarm_fraction: f64,
}

impl Default for TrainParams {
    /// Five penalties a decade apart, three folds, 1 % of `none` patches.
    fn default() -> Self {
        Self {
            lambdas: vec![1e-1, 1e-2, 1e-3, 1e-4, 1e-5],
            folds: 3,
            optimiser: LbfgsParams {
                grad_tol: 1e-5,
                max_iter: 500,
                ..LbfgsParams::default()
            },
            max_false_alarm_fraction: 0.01,
        }
    }
}

/// Settings checked by [`TrainParams::validate`]; penalties sorted largest first.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidTrainParams {
    lambdas: Vec<f64>,
    folds: usize,
    optimiser: ValidLbfgsParams,
    max_false_alarm_fraction: f64,
}

impl TrainParams {
    /// The checked settings, or the first out-of-range field.
    pub fn validate(&self) -> Result<ValidTrainParams, DetectError> {
        let bad = |field, reason: String| Err(DetectError::InvalidParam { field, reason });
        if self.lambdas.is_empty() {
            return bad("lambdas", "at least one penalty".to_owned());
        }
        if let Some(l) = self.lambdas.iter().find(|l| !(l.is_finite() && **l > 0.0)) {
            return bad("lambdas", format!("each must be finite and > 0, got {l}"));
        }
        if self.folds < 2 {
            return bad("folds", format!("must be >= 2, got {}", self.folds));
        }
        if !(0.0..1.0).contains(&self.max_false_alarm_fraction) {
            return bad(
                "max_false_alarm_fraction",
                format!("must be in [0, 1), got {}", self.max_false_alarm_fraction),
            );
        }
        let mut lambdas = self.lambdas.clone();
        lambdas.sort_by(|a, b| b.total_cmp(a));
        lambdas.dedup();
        Ok(ValidTrainParams {
            lambdas,
            folds: self.folds,
            optimiser: self.optimiser.validate()?,
            max_false_alarm_fraction: self.max_false_alarm_fraction,
        })
    }
}

/// Where a training run is, for the caller's progress report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Progress {
    /// Fits finished.
    pub fits_done: usize,
    /// Fits in the whole run (folds × penalties + 1).
    pub fits_total: usize,
    /// Optimiser iterations of the current fit.
    pub iteration: usize,
}

/// Cross-validation score of one penalty.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PenaltyScore {
    /// `λ`.
    pub lambda: f64,
    /// Held-out class-balanced log-loss per fold.
    pub fold_log_loss: Vec<f64>,
    /// Their mean.
    pub mean_log_loss: f64,
    /// Optimiser iterations per fold.
    pub fold_iterations: Vec<usize>,
}

/// Counts of true class (row) against called class (column), in [`Class::ALL`] order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Default)]
pub struct Confusion {
    /// `counts[true][called]`.
    pub counts: [[usize; Class::COUNT]; Class::COUNT],
}

impl Confusion {
    /// Adds one row's outcome.
    pub fn add(&mut self, truth: Class, called: Class) {
        self.counts[truth.index()][called.index()] += 1;
    }

    /// Rows of class `c` called `c`, and rows of class `c`.
    pub fn recall(&self, c: Class) -> (usize, usize) {
        let row = &self.counts[c.index()];
        (row[c.index()], row.iter().sum())
    }
}

/// What a training run measured, stored with the model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainReport {
    /// Rows per class, in [`Class::ALL`] order.
    pub rows_per_class: [usize; Class::COUNT],
    /// Distinct groups.
    pub groups: usize,
    /// Folds.
    pub folds: usize,
    /// Every penalty's score, largest `λ` first.
    pub search: Vec<PenaltyScore>,
    /// The chosen `λ`.
    pub lambda: f64,
    /// The chosen threshold.
    pub threshold: f64,
    /// Out-of-fold decisions at the chosen `λ` and threshold.
    pub out_of_fold: Confusion,
    /// The final fit.
    pub fit: LbfgsReport,
}

/// splitmix64: a fixed mixing of group ids into a fold order.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The fold of every row (see the module docs); `folds >= 1`.
pub fn folds_of(labels: &[Class], groups: &[u64], folds: usize) -> Vec<usize> {
    let mut first_class: std::collections::BTreeMap<u64, Class> = Default::default();
    for (g, c) in groups.iter().zip(labels) {
        first_class.entry(*g).or_insert(*c);
    }
    let mut fold_of_group = std::collections::HashMap::new();
    let mut next = 0;
    for class in Class::ALL {
        let mut gs: Vec<u64> = first_class
            .iter()
            .filter(|(_, c)| **c == class)
            .map(|(g, _)| *g)
            .collect();
        gs.sort_by_key(|g| (mix(*g), *g));
        for g in gs {
            fold_of_group.insert(g, next % folds);
            next += 1;
        }
    }
    groups.iter().map(|g| fold_of_group[g]).collect()
}

/// Checks the dataset; returns the classes present (none first).
fn check(data: &Dataset<'_>, folds: usize) -> Result<Vec<Class>, DetectError> {
    let n = data.labels.len();
    let d = data.feature.len();
    if n == 0 {
        return Err(DetectError::Dataset("no labelled patches".to_owned()));
    }
    if d == 0 || data.features.len() != n * d {
        return Err(DetectError::Dimension {
            what: "features",
            got: data.features.len(),
            expected: n * d.max(1),
        });
    }
    if data.groups.len() != n {
        return Err(DetectError::Dimension {
            what: "groups",
            got: data.groups.len(),
            expected: n,
        });
    }
    if let Some(i) = data.features.iter().position(|v| !v.is_finite()) {
        return Err(DetectError::Dataset(format!(
            "row {} feature {} is not finite",
            i / d,
            i % d
        )));
    }
    let mut counts = [0usize; Class::COUNT];
    for c in data.labels {
        counts[c.index()] += 1;
    }
    let present: Vec<Class> = Class::ALL
        .into_iter()
        .filter(|c| counts[c.index()] > 0)
        .collect();
    if counts[Class::None.index()] == 0 || present.len() < 2 {
        let listed: Vec<String> = Class::ALL
            .iter()
            .map(|c| format!("{} {}", c.name(), counts[c.index()]))
            .collect();
        return Err(DetectError::Dataset(format!(
            "needs `none` patches and at least one defect class; got {}",
            listed.join(", ")
        )));
    }
    let mut distinct: Vec<u64> = data.groups.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    if distinct.len() < folds {
        return Err(DetectError::Dataset(format!(
            "{} groups cannot fill {folds} folds",
            distinct.len()
        )));
    }
    Ok(present)
}

/// A fit on `rows`: the classes present in them, the standardiser and `θ`.
struct Fit {
    classes: Vec<Class>,
    standardiser: Standardiser,
    theta: Vec<f64>,
    report: LbfgsReport,
}

fn fit_rows(
    data: &Dataset<'_>,
    rows: &[usize],
    lambda: f64,
    warm: Option<&Fit>,
    optimiser: ValidLbfgsParams,
    keep_going: &dyn Fn(usize) -> bool,
) -> Result<Fit, DetectError> {
    let d = data.feature.len();
    let mut present = [false; Class::COUNT];
    for &r in rows {
        present[data.labels[r].index()] = true;
    }
    let classes: Vec<Class> = Class::ALL
        .into_iter()
        .filter(|c| present[c.index()])
        .collect();
    let mut local = [usize::MAX; Class::COUNT];
    for (i, c) in classes.iter().enumerate() {
        local[c.index()] = i;
    }
    let labels: Vec<usize> = data.labels.iter().map(|c| local[c.index()]).collect();
    let standardiser = match warm {
        Some(w) => w.standardiser.clone(),
        None => Standardiser::fit(data.features, d, rows),
    };
    let design = Design::new(
        data.features,
        d,
        rows,
        &labels,
        classes.len(),
        &standardiser,
    );
    let k = classes.len();
    let mut theta = match warm {
        Some(w) if w.classes == classes => w.theta.clone(),
        _ => vec![0.0; (d + 1) * k],
    };
    let mut loss = Loss {
        design: &design,
        lambda,
    };
    let report = lbfgs::minimise(&mut loss, &mut theta, optimiser, keep_going)?;
    Ok(Fit {
        classes,
        standardiser,
        theta,
        report,
    })
}

/// Probabilities over [`Class::ALL`] of `rows` under `fit` (0 for classes it lacks).
fn predict_rows(data: &Dataset<'_>, rows: &[usize], fit: &Fit) -> Vec<[f64; Class::COUNT]> {
    let d = data.feature.len();
    let dummy = vec![0usize; data.labels.len()];
    let design = Design::new(
        data.features,
        d,
        rows,
        &dummy,
        fit.classes.len(),
        &fit.standardiser,
    );
    logistic::predict_design(&design, &fit.theta)
        .into_iter()
        .map(|p| {
            let mut full = [0.0; Class::COUNT];
            for (c, v) in fit.classes.iter().zip(p) {
                full[c.index()] = v;
            }
            full
        })
        .collect()
}

/// `−Σ_c (1/K) mean_{i∈c} log P(c | x_i)` over the classes present in `rows`.
fn balanced_log_loss(labels: &[Class], rows: &[usize], p: &[[f64; Class::COUNT]]) -> f64 {
    let mut sum = [0.0f64; Class::COUNT];
    let mut count = [0usize; Class::COUNT];
    for (&r, pr) in rows.iter().zip(p) {
        let c = labels[r].index();
        sum[c] -= pr[c].max(1e-15).ln();
        count[c] += 1;
    }
    let present: Vec<usize> = (0..Class::COUNT).filter(|&c| count[c] > 0).collect();
    #[allow(clippy::cast_precision_loss)]
    let k = present.len() as f64;
    #[allow(clippy::cast_precision_loss)]
    present.iter().map(|&c| sum[c] / count[c] as f64 / k).sum()
}

/// The lowest threshold `τ ∈ [1/2, 1]` at which at most `fraction` of `scores` are
/// `> τ` (the decision rule is strict, so `τ = 1` calls nothing).
pub fn threshold_for_false_alarms(scores: &[f64], fraction: f64) -> f64 {
    let mut s: Vec<f64> = scores.to_vec();
    s.sort_by(|a, b| b.total_cmp(a));
    #[allow(
        clippy::cast_precision_loss,
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss
    )]
    let allowed = (fraction * s.len() as f64).floor() as usize;
    // The first score that must not pass; ties with it do not pass either.
    let tau = s.get(allowed).copied().unwrap_or(0.0);
    tau.clamp(0.5, 1.0)
}

/// One fit on every row of `data` at penalty `lambda`, without a search: the
/// model's threshold is 1/2. For comparisons with other implementations and for
/// callers that chose `λ` themselves.
pub fn fit_penalty(
    data: &Dataset<'_>,
    lambda: f64,
    optimiser: LbfgsParams,
    keep_going: &dyn Fn(usize) -> bool,
) -> Result<(Model, LbfgsReport), DetectError> {
    if !(lambda.is_finite() && lambda > 0.0) {
        return Err(DetectError::InvalidParam {
            field: "lambda",
            reason: format!("must be finite and > 0, got {lambda}"),
        });
    }
    check(data, 1)?;
    let all: Vec<usize> = (0..data.labels.len()).collect();
    let fit = fit_rows(data, &all, lambda, None, optimiser.validate()?, keep_going)?;
    let (coefficients, intercepts) =
        logistic::split_theta(&fit.theta, data.feature.len(), fit.classes.len());
    let model = Model {
        feature: data.feature,
        classes: fit.classes,
        standardiser: fit.standardiser,
        coefficients,
        intercepts,
        lambda,
        threshold: 0.5,
    };
    Ok((model, fit.report))
}

/// Trains a model on `data` (see the module docs). `keep_going` is called after
/// every optimiser iteration; `false` cancels.
pub fn train(
    data: &Dataset<'_>,
    params: &ValidTrainParams,
    keep_going: &dyn Fn(Progress) -> bool,
) -> Result<(Model, TrainReport), DetectError> {
    let present = check(data, params.folds)?;
    let n = data.labels.len();
    let fold = folds_of(data.labels, data.groups, params.folds);
    let fits_total = params.folds * params.lambdas.len() + 1;
    let mut fits_done = 0;
    let mut fold_loss = vec![vec![0.0; params.folds]; params.lambdas.len()];
    let mut fold_iterations = vec![vec![0usize; params.folds]; params.lambdas.len()];
    // Out-of-fold probabilities per penalty.
    let mut oof = vec![vec![[0.0; Class::COUNT]; n]; params.lambdas.len()];
    let mut warm_for_final: Vec<Option<Fit>> = (0..params.lambdas.len()).map(|_| None).collect();
    for f in 0..params.folds {
        let train_rows: Vec<usize> = (0..n).filter(|&r| fold[r] != f).collect();
        let test_rows: Vec<usize> = (0..n).filter(|&r| fold[r] == f).collect();
        let mut warm: Option<Fit> = None;
        for (li, &lambda) in params.lambdas.iter().enumerate() {
            let hook = |iteration| {
                keep_going(Progress {
                    fits_done,
                    fits_total,
                    iteration,
                })
            };
            let fit = fit_rows(
                data,
                &train_rows,
                lambda,
                warm.as_ref(),
                params.optimiser,
                &hook,
            )?;
            let p = predict_rows(data, &test_rows, &fit);
            fold_loss[li][f] = balanced_log_loss(data.labels, &test_rows, &p);
            fold_iterations[li][f] = fit.report.iterations;
            for (&r, pr) in test_rows.iter().zip(p) {
                oof[li][r] = pr;
            }
            fits_done += 1;
            if f == 0 {
                warm_for_final[li] = Some(Fit {
                    classes: fit.classes.clone(),
                    standardiser: fit.standardiser.clone(),
                    theta: fit.theta.clone(),
                    report: fit.report,
                });
            }
            warm = Some(fit);
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let search: Vec<PenaltyScore> = params
        .lambdas
        .iter()
        .enumerate()
        .map(|(li, &lambda)| PenaltyScore {
            lambda,
            mean_log_loss: fold_loss[li].iter().sum::<f64>() / params.folds as f64,
            fold_log_loss: fold_loss[li].clone(),
            fold_iterations: fold_iterations[li].clone(),
        })
        .collect();
    let best = search
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.mean_log_loss.total_cmp(&b.1.mean_log_loss))
        .map_or(0, |(i, _)| i);
    let lambda = params.lambdas[best];
    let none_scores: Vec<f64> = (0..n)
        .filter(|&r| data.labels[r] == Class::None)
        .map(|r| 1.0 - oof[best][r][Class::None.index()])
        .collect();
    let threshold = threshold_for_false_alarms(&none_scores, params.max_false_alarm_fraction);
    let mut out_of_fold = Confusion::default();
    for (p, &truth) in oof[best].iter().zip(data.labels) {
        let d = logistic::decide(&Class::ALL, p.to_vec(), threshold);
        out_of_fold.add(truth, d.class);
    }
    // The final fit: every row, its own standardisation, warm-started from fold 0's
    // coefficients at the chosen penalty.
    let all: Vec<usize> = (0..n).collect();
    let standardiser = Standardiser::fit(data.features, data.feature.len(), &all);
    let warm = warm_for_final[best].take().map(|w| Fit {
        standardiser: standardiser.clone(),
        ..w
    });
    let hook = |iteration| {
        keep_going(Progress {
            fits_done,
            fits_total,
            iteration,
        })
    };
    let fit = fit_rows(data, &all, lambda, warm.as_ref(), params.optimiser, &hook)?;
    debug_assert_eq!(fit.classes, present);
    let (coefficients, intercepts) =
        logistic::split_theta(&fit.theta, data.feature.len(), fit.classes.len());
    let mut rows_per_class = [0usize; Class::COUNT];
    for c in data.labels {
        rows_per_class[c.index()] += 1;
    }
    let mut distinct: Vec<u64> = data.groups.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    let model = Model {
        feature: data.feature,
        classes: fit.classes,
        standardiser: fit.standardiser,
        coefficients,
        intercepts,
        lambda,
        threshold,
    };
    let report = TrainReport {
        rows_per_class,
        groups: distinct.len(),
        folds: params.folds,
        search,
        lambda,
        threshold,
        out_of_fold,
        fit: fit.report,
    };
    Ok((model, report))
}
