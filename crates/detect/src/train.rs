//! Training: the penalty by grouped cross-validation, the threshold from
//! out-of-fold probabilities, then the fit on every row.
//!
//! 1. **Folds.** The rows used are grouped (a defect's passages, or a stretch of plain
//!    track, form one group) and whole groups are dealt to `folds` folds, class by
//!    class, in an order mixed from the group id: a group never straddles folds, and
//!    each fold gets about `1/folds` of each class's groups.
//! 2. **Penalty.** For each fold, the model is fitted on the other folds (with their
//!    own standardisation; of their `none` rows at most `max_search_none_patches`,
//!    chosen as below) for every `λ` of the grid, from the largest down, each fit
//!    warm-started from the previous one. Every held-out row is scored. The score is the held-out class-balanced
//!    log-loss, `−Σ_c (1/K) mean_{i∈c} log P(c | x_i)`; the `λ` with the lowest mean
//!    over the folds is chosen.
//! 3. **Threshold.** On the out-of-fold probabilities at that `λ`, the defect score
//!    `1 − P(none)` of the `none` rows the detector would report (peak at or above the
//!    floor of the defect class they would be called) is ranked; the threshold is the lowest at which at most
//!    `max_false_alarms_per_channel_km × none_channel_km` of them score above it
//!    (scaled to the `none` rows used), and never below 1/2 (a patch is never called a
//!    defect while `none` is more probable).
//! 4. **Model.** Standardisation and fit on every row used at the chosen `λ`.
//!
//! Plain track gives far more candidates than defects do, so at most
//! `max_none_patches` `none` rows are used, chosen by a fixed mixing of (group, row):
//! the same dataset gives the same model.

use serde::Serialize;

use crate::channel::PeakFloors;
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
    /// The high-passed peak at each row's centre, m/s² (the detector's post-filter
    /// reads it).
    pub peaks_m_per_s2: &'a [f32],
    /// Channel-km of defect-free track the `none` rows were screened from.
    pub none_channel_km: f64,
    /// Set when the rows are the ones kept of more that were screened
    /// (`dataset::TrainingSet::with_none_cap`); `None`: these rows are all.
    pub screened: Option<Screened<'a>>,
}

/// What a dataset that kept only some of its `none` rows was screened from.
#[derive(Debug, Clone, Copy)]
pub struct Screened<'a> {
    /// Each row's index among every row screened, ascending: the `r` of the
    /// reproducible choice of `none` rows, so the kept rows are chosen, ordered and
    /// thinned as they would be among all.
    pub row_ids: &'a [u64],
    /// `none` rows screened, kept or not.
    pub none_rows: usize,
}

impl Dataset<'_> {
    /// `none` rows screened, these and any left out.
    fn none_rows_screened(&self) -> usize {
        self.screened.map_or_else(
            || self.labels.iter().filter(|c| **c == Class::None).count(),
            |s| s.none_rows,
        )
    }

    /// Row `r`'s index among every row screened.
    fn row_id(&self, r: usize) -> u64 {
        self.screened.map_or(r as u64, |s| s.row_ids[r])
    }
}

/// Unchecked training settings; [`TrainParams::validate`] checks them.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainParams {
    /// Penalties `λ` to cross-validate (each finite, `> 0`).
    pub lambdas: Vec<f64>,
    /// Folds of the cross-validation, `>= 2`.
    pub folds: usize,
    /// Optimiser settings of the cross-validation's fits.
    pub search_optimiser: LbfgsParams,
    /// Optimiser settings of the final fit.
    pub optimiser: LbfgsParams,
    /// At most this many `none` rows are used (a reproducible choice), `>= 1`.
    pub max_none_patches: usize,
    /// Of a fold's training rows, the penalty search's fits use at most this many
    /// `none` rows (the same choice), `>= 1`: the search's cost is its rows.
    pub max_search_none_patches: usize,
    /// The detector's post-filter: a patch below its class's floor is never reported.
    pub floors: PeakFloors,
    /// Target false alarms per channel-km of defect-free track, `>= 0`.
    pub max_false_alarms_per_channel_km: f64,
}

impl Default for TrainParams {
    /// Five penalties a decade apart (10 … 0.001), three folds, the search to
    /// `‖∇L‖∞ ≤ min(3e-4, 0.01·λ)` (every fit equally close to its optimum) and the final
    /// fit to `1e-5`, 15 000 `none` rows, the default floors, and a fifth of the spec's 0.5 false alarms per channel-km (room
    /// for data that differ from the training data).
    fn default() -> Self {
        Self {
            lambdas: vec![1e1, 1e0, 1e-1, 1e-2, 1e-3],
            folds: 3,
            search_optimiser: LbfgsParams {
                grad_tol: 3e-4,
                max_iter: 500,
                ..LbfgsParams::default()
            },
            optimiser: LbfgsParams {
                grad_tol: 1e-5,
                max_iter: 1000,
                ..LbfgsParams::default()
            },
            max_none_patches: 15_000,
            max_search_none_patches: 4_000,
            floors: PeakFloors::default(),
            max_false_alarms_per_channel_km: 0.1,
        }
    }
}

/// Settings checked by [`TrainParams::validate`]; penalties sorted largest first.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidTrainParams {
    lambdas: Vec<f64>,
    folds: usize,
    search_optimiser: ValidLbfgsParams,
    pub(crate) optimiser: ValidLbfgsParams,
    pub(crate) max_none_patches: usize,
    max_search_none_patches: usize,
    floors: PeakFloors,
    max_false_alarms_per_channel_km: f64,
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
        if self.max_none_patches == 0 {
            return bad("max_none_patches", "must be >= 1".to_owned());
        }
        if self.max_search_none_patches == 0 {
            return bad("max_search_none_patches", "must be >= 1".to_owned());
        }
        let v = self.max_false_alarms_per_channel_km;
        if !(v.is_finite() && v >= 0.0) {
            return bad(
                "max_false_alarms_per_channel_km",
                format!("must be finite and >= 0, got {v}"),
            );
        }
        let mut lambdas = self.lambdas.clone();
        lambdas.sort_by(|a, b| b.total_cmp(a));
        lambdas.dedup();
        Ok(ValidTrainParams {
            lambdas,
            folds: self.folds,
            search_optimiser: self.search_optimiser.validate()?,
            optimiser: self.optimiser.validate()?,
            max_none_patches: self.max_none_patches,
            max_search_none_patches: self.max_search_none_patches,
            floors: self.floors.validate()?,
            max_false_alarms_per_channel_km: self.max_false_alarms_per_channel_km,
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
    /// Rows used per class, in [`Class::ALL`] order.
    pub rows_per_class: [usize; Class::COUNT],
    /// `none` rows offered (before the cap).
    pub none_rows_offered: usize,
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
    /// Out-of-fold reportable `none` rows called defects, per channel-km.
    pub out_of_fold_false_alarms_per_channel_km: f64,
    /// The final fit.
    pub fit: LbfgsReport,
}

/// splitmix64 (Steele, Lea & Flood 2014): the fixed mixing behind every reproducible
/// choice of training (fold order, the `none` rows kept).
pub fn mix(mut z: u64) -> u64 {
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
    for (what, got) in [
        ("groups", data.groups.len()),
        ("peaks_m_per_s2", data.peaks_m_per_s2.len()),
        (
            "screened.row_ids",
            data.screened.map_or(n, |s| s.row_ids.len()),
        ),
    ] {
        if got != n {
            return Err(DetectError::Dimension {
                what,
                got,
                expected: n,
            });
        }
    }
    if !(data.none_channel_km.is_finite() && data.none_channel_km >= 0.0) {
        return Err(DetectError::Dataset(format!(
            "none_channel_km must be finite and >= 0, got {}",
            data.none_channel_km
        )));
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

/// Rows ready for fitting: the classes present in them, their standardisation and
/// design, built once and fitted at every penalty.
pub(crate) struct Prepared {
    pub(crate) classes: Vec<Class>,
    pub(crate) standardiser: Standardiser,
    design: Design,
}

impl Prepared {
    pub(crate) fn new(data: &Dataset<'_>, rows: &[usize]) -> Self {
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
        let standardiser = Standardiser::fit(data.features, d, rows);
        let design = Design::new(
            data.features,
            d,
            rows,
            &labels,
            classes.len(),
            &standardiser,
        );
        Self {
            classes,
            standardiser,
            design,
        }
    }

    /// `θ` at penalty `lambda`, from `warm` when it has this model's classes.
    pub(crate) fn fit(
        &self,
        d: usize,
        lambda: f64,
        warm: Option<(&[Class], &[f64])>,
        optimiser: ValidLbfgsParams,
        keep_going: &dyn Fn(usize) -> bool,
    ) -> Result<Fit, DetectError> {
        let k = self.classes.len();
        let mut theta = match warm {
            Some((classes, theta)) if classes == self.classes => theta.to_vec(),
            _ => vec![0.0; (d + 1) * k],
        };
        let mut loss = Loss {
            design: &self.design,
            lambda,
        };
        let report = lbfgs::minimise(&mut loss, &mut theta, optimiser, keep_going)?;
        Ok(Fit {
            classes: self.classes.clone(),
            theta,
            report,
        })
    }
}

/// The model of a fit on `prepared`'s rows.
fn model_of(
    feature: FeatureDef,
    prepared: Prepared,
    fit: Fit,
    lambda: f64,
    threshold: f64,
) -> Model {
    let (coefficients, intercepts) =
        logistic::split_theta(&fit.theta, feature.len(), fit.classes.len());
    Model {
        feature,
        classes: fit.classes,
        standardiser: prepared.standardiser,
        coefficients,
        intercepts,
        lambda,
        threshold,
    }
}

/// A fit's classes and `θ`.
#[derive(Debug, Clone)]
pub(crate) struct Fit {
    pub(crate) classes: Vec<Class>,
    pub(crate) theta: Vec<f64>,
    pub(crate) report: LbfgsReport,
}

impl Fit {
    /// A warm start from this fit.
    fn warm(&self) -> (&[Class], &[f64]) {
        (&self.classes, &self.theta)
    }
}

/// Probabilities over [`Class::ALL`] of `rows` under `fit` (0 for classes it lacks).
pub(crate) fn predict_rows(
    data: &Dataset<'_>,
    rows: &[usize],
    standardiser: &Standardiser,
    fit: &Fit,
) -> Vec<[f64; Class::COUNT]> {
    let d = data.feature.len();
    let dummy = vec![0usize; data.labels.len()];
    let design = Design::new(
        data.features,
        d,
        rows,
        &dummy,
        fit.classes.len(),
        standardiser,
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

/// The lowest threshold `τ ∈ [1/2, 1]` at which at most `allowed` of `scores` are
/// `> τ` (the decision rule is strict, so `τ = 1` calls nothing).
pub fn threshold_for_false_alarms(scores: &[f64], allowed: usize) -> f64 {
    let mut s: Vec<f64> = scores.to_vec();
    s.sort_by(|a, b| b.total_cmp(a));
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
    let prepared = Prepared::new(data, &all);
    let fit = prepared.fit(
        data.feature.len(),
        lambda,
        None,
        optimiser.validate()?,
        keep_going,
    )?;
    let report = fit.report;
    Ok((model_of(data.feature, prepared, fit, lambda, 0.5), report))
}

/// The rows training uses: every defect row and at most `max_none` `none` rows, taken
/// in an order mixed from (group, row) so the choice is reproducible and spread over
/// the groups. Returns the rows and the fraction of `none` rows kept.
pub(crate) fn selected_rows(data: &Dataset<'_>, max_none: usize) -> (Vec<usize>, f64) {
    let all: Vec<usize> = (0..data.labels.len()).collect();
    let rows = thinned(data, &all, max_none);
    let n_none = data.none_rows_screened();
    let kept = rows
        .iter()
        .filter(|&&r| data.labels[r] == Class::None)
        .count();
    #[allow(clippy::cast_precision_loss)]
    let fraction = if n_none == 0 {
        1.0
    } else {
        kept as f64 / n_none as f64
    };
    (rows, fraction)
}

/// `rows` with at most `max_none` of their `none` rows (in the mixed order of
/// [`selected_rows`]), sorted.
fn thinned(data: &Dataset<'_>, rows: &[usize], max_none: usize) -> Vec<usize> {
    let mut none: Vec<usize> = rows
        .iter()
        .copied()
        .filter(|&r| data.labels[r] == Class::None)
        .collect();
    if none.len() > max_none {
        none.sort_by_key(|&r| {
            let id = data.row_id(r);
            (mix(data.groups[r] ^ mix(id)), id)
        });
        none.truncate(max_none);
    }
    let mut out: Vec<usize> = rows
        .iter()
        .copied()
        .filter(|&r| data.labels[r] != Class::None)
        .collect();
    out.extend(none);
    out.sort_unstable();
    out
}

/// Trains a model on `data` (see the module docs). `keep_going` is called after
/// every optimiser iteration; `false` cancels.
pub fn train(
    data: &Dataset<'_>,
    params: &ValidTrainParams,
    keep_going: &dyn Fn(Progress) -> bool,
) -> Result<(Model, TrainReport), DetectError> {
    let present = check(data, params.folds)?;
    let d = data.feature.len();
    let (rows, none_kept) = selected_rows(data, params.max_none_patches);
    // Folds over the rows used: a group none of whose rows is used takes no place in
    // the dealing, so the folds do not depend on rows left out.
    let fold_of_used = folds_of(
        &rows.iter().map(|&r| data.labels[r]).collect::<Vec<_>>(),
        &rows.iter().map(|&r| data.groups[r]).collect::<Vec<_>>(),
        params.folds,
    );
    let n_lambdas = params.lambdas.len();
    let fits_total = params.folds * n_lambdas + 1;
    let mut fits_done = 0;
    let mut fold_loss = vec![vec![0.0; params.folds]; n_lambdas];
    let mut fold_iterations = vec![vec![0usize; params.folds]; n_lambdas];
    // Out-of-fold probabilities per penalty, indexed like `rows`.
    let mut oof = vec![vec![[0.0; Class::COUNT]; rows.len()]; n_lambdas];
    // The previous fold's fit at each penalty: the warm start of the next fold.
    let mut previous_fold: Vec<Option<Fit>> = vec![None; n_lambdas];
    for f in 0..params.folds {
        let (train_rows, test_at): (Vec<usize>, Vec<usize>) = {
            let mut train_rows = Vec::new();
            let mut test_at = Vec::new();
            for (i, &r) in rows.iter().enumerate() {
                if fold_of_used[i] == f {
                    test_at.push(i);
                } else {
                    train_rows.push(r);
                }
            }
            (train_rows, test_at)
        };
        let test_rows: Vec<usize> = test_at.iter().map(|&i| rows[i]).collect();
        let train_rows = thinned(data, &train_rows, params.max_search_none_patches);
        let prepared = Prepared::new(data, &train_rows);
        let mut previous_lambda: Option<Fit> = None;
        for li in 0..n_lambdas {
            let hook = |iteration| {
                keep_going(Progress {
                    fits_done,
                    fits_total,
                    iteration,
                })
            };
            // Fold 0 walks down the penalties; later folds start where the previous
            // fold ended at the same penalty (closer than the next penalty's solution).
            let warm = previous_fold[li]
                .as_ref()
                .or(previous_lambda.as_ref())
                .map(Fit::warm);
            // ‖θ − θ*‖ ≤ ‖∇L‖/λ (the loss is λ-strongly convex in W): a gradient
            // tolerance of 1 % of λ keeps every fit of the search as close to its optimum,
            // so a weak penalty is not scored on a fit stopped early.
            let lambda = params.lambdas[li];
            let optimiser = params.search_optimiser.with_grad_tol_at_most(0.01 * lambda);
            let fit = prepared.fit(d, lambda, warm, optimiser, &hook)?;
            let p = predict_rows(data, &test_rows, &prepared.standardiser, &fit);
            fold_loss[li][f] = balanced_log_loss(data.labels, &test_rows, &p);
            fold_iterations[li][f] = fit.report.iterations;
            for (&i, pr) in test_at.iter().zip(p) {
                oof[li][i] = pr;
            }
            fits_done += 1;
            previous_fold[li] = Some(fit.clone());
            previous_lambda = Some(fit);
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
    // The false-alarm budget: reportable `none` patches (peak at or above the floor of
    // the defect class they would be called) allowed above the threshold, scaled to the
    // `none` rows kept.
    let none_scores: Vec<f64> = rows
        .iter()
        .enumerate()
        .filter(|&(i, &r)| {
            let called = logistic::decide(&Class::ALL, oof[best][i].to_vec(), 0.0).class;
            data.labels[r] == Class::None
                && f64::from(data.peaks_m_per_s2[r]) >= params.floors.of(called)
        })
        .map(|(i, _)| 1.0 - oof[best][i][Class::None.index()])
        .collect();
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let allowed = (params.max_false_alarms_per_channel_km * data.none_channel_km * none_kept)
        .floor() as usize;
    let threshold = threshold_for_false_alarms(&none_scores, allowed);
    let mut out_of_fold = Confusion::default();
    for (p, &r) in oof[best].iter().zip(&rows) {
        let d = logistic::decide(&Class::ALL, p.to_vec(), threshold);
        out_of_fold.add(data.labels[r], d.class);
    }
    let out_of_fold_false_alarms = none_scores.iter().filter(|&&s| s > threshold).count();
    // The final fit: the selected rows, their own standardisation, warm-started from
    // the last fold's coefficients at the chosen penalty.
    let prepared = Prepared::new(data, &rows);
    let hook = |iteration| {
        keep_going(Progress {
            fits_done,
            fits_total,
            iteration,
        })
    };
    let fit = prepared.fit(
        d,
        lambda,
        previous_fold[best].as_ref().map(Fit::warm),
        params.optimiser,
        &hook,
    )?;
    debug_assert_eq!(fit.classes, present);
    let mut rows_per_class = [0usize; Class::COUNT];
    for &r in &rows {
        rows_per_class[data.labels[r].index()] += 1;
    }
    let mut distinct: Vec<u64> = rows.iter().map(|&r| data.groups[r]).collect();
    distinct.sort_unstable();
    distinct.dedup();
    let final_fit = fit.report;
    let model = model_of(data.feature, prepared, fit, lambda, threshold);
    #[allow(clippy::cast_precision_loss)]
    let report = TrainReport {
        rows_per_class,
        none_rows_offered: data.none_rows_screened(),
        groups: distinct.len(),
        folds: params.folds,
        search,
        lambda,
        threshold,
        out_of_fold,
        out_of_fold_false_alarms_per_channel_km: if data.none_channel_km > 0.0 {
            out_of_fold_false_alarms as f64 / (data.none_channel_km * none_kept)
        } else {
            0.0
        },
        fit: final_fit,
    };
    Ok((model, report))
}
