//! Multinomial logistic regression with an L2 penalty on standardised features.
//!
//! For classes `c = 1 … K`, standardised features `x̃ ∈ ℝᵈ`, weights `W ∈ ℝᵈˣᴷ` and
//! intercepts `b ∈ ℝᴷ`: `P(c | x) = exp(z_c) / Σ_k exp(z_k)` with `z = Wᵀx̃ + b`.
//! Training minimises
//!
//! `L(W, b) = Σ_i s_i·(log Σ_k exp(z_ik) − z_{i,y_i}) + (λ/2)·‖W‖²_F`
//!
//! with sample weights `s_i = w_{y_i} / Σ_j w_{y_j}` (summing to 1) and the class
//! weights `w_c = n / (K·n_c)` ("balanced"), so each class weighs the same however
//! rare it is. The intercepts are not penalised. This is scikit-learn's
//! `LogisticRegression(C, class_weight="balanced")` objective up to a constant
//! factor, with `C = 1 / (λ·n)`. Its gradient:
//! `∂L/∂W = X̃ᵀR + λW`, `∂L/∂b = Σ_i R_i` with `R_ic = s_i·(P_ic − [c = y_i])`.
//!
//! The standardised design is held row-major in f32 (the patches' own precision) and
//! every product accumulates in f64, so the objective is smooth to f64 rounding and the
//! optimiser can converge tightly. One evaluation streams the rows once: each row's
//! logits, loss, residual and its share of `X̃ᵀR` together, in tasks of
//! `ROWS_PER_TASK` rows on the rayon pool, summed in task order (deterministic).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::features::FeatureDef;
use crate::lbfgs::Objective;
use crate::{Class, DetectError};

/// Features whose standard deviation is below this keep scale 1 (constant features).
const MIN_SCALE: f64 = 1e-9;

/// `x̃_j = (x_j − mean_j) / scale_j`, fitted on the training rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Standardiser {
    /// Per-feature mean.
    pub mean: Vec<f32>,
    /// Per-feature standard deviation (population), 1 where it is ~0.
    pub scale: Vec<f32>,
}

impl Standardiser {
    /// Mean and standard deviation of the rows `rows` of `x` (row-major, `d` columns).
    pub fn fit(x: &[f32], d: usize, rows: &[usize]) -> Self {
        let mut sum = vec![0.0f64; d];
        let mut sum_sq = vec![0.0f64; d];
        for &r in rows {
            for ((s, q), &v) in sum.iter_mut().zip(&mut sum_sq).zip(&x[r * d..(r + 1) * d]) {
                let v = f64::from(v);
                *s += v;
                *q += v * v;
            }
        }
        #[allow(clippy::cast_precision_loss)]
        let n = rows.len().max(1) as f64;
        let mut mean = Vec::with_capacity(d);
        let mut scale = Vec::with_capacity(d);
        for (s, q) in sum.iter().zip(&sum_sq) {
            let m = s / n;
            let var = (q / n - m * m).max(0.0);
            let sd = var.sqrt();
            #[allow(clippy::cast_possible_truncation)]
            {
                mean.push(m as f32);
                scale.push(if sd > MIN_SCALE * m.abs().max(1.0) {
                    sd as f32
                } else {
                    1.0
                });
            }
        }
        Self { mean, scale }
    }

    /// Standardise `x` in place.
    pub fn apply(&self, x: &mut [f32]) {
        for ((v, m), s) in x.iter_mut().zip(&self.mean).zip(&self.scale) {
            *v = (*v - m) / s;
        }
    }
}

/// Lanes of the kernels: every model is evaluated as if it had all [`Class::COUNT`]
/// classes, the absent ones with zero weights (4 lanes vectorise as well as 2 or 3).
const LANES: usize = Class::COUNT;

/// Standardised training rows (row-major f32), labels (class indices) and weights.
#[derive(Debug, Clone)]
pub(crate) struct Design {
    rows: Vec<f32>,
    labels: Vec<usize>,
    /// `s_i`, summing to 1.
    weights: Vec<f64>,
    n_features: usize,
    n_classes: usize,
}

impl Design {
    /// Rows `rows` of `x` standardised by `st`; `labels[r]` indexes the model's classes.
    pub(crate) fn new(
        x: &[f32],
        d: usize,
        rows: &[usize],
        labels: &[usize],
        n_classes: usize,
        st: &Standardiser,
    ) -> Self {
        let mut counts = vec![0usize; n_classes];
        for &r in rows {
            counts[labels[r]] += 1;
        }
        let present = counts.iter().filter(|&&c| c > 0).count().max(1);
        #[allow(clippy::cast_precision_loss)]
        let class_weight: Vec<f64> = counts
            .iter()
            .map(|&c| {
                if c == 0 {
                    0.0
                } else {
                    rows.len() as f64 / (present as f64 * c as f64)
                }
            })
            .collect();
        let raw: Vec<f64> = rows.iter().map(|&r| class_weight[labels[r]]).collect();
        let total: f64 = raw.iter().sum();
        let weights = raw.iter().map(|w| w / total).collect();
        let mut data = Vec::with_capacity(rows.len() * d);
        for &r in rows {
            let start = data.len();
            data.extend_from_slice(&x[r * d..(r + 1) * d]);
            st.apply(&mut data[start..]);
        }
        Self {
            rows: data,
            labels: rows.iter().map(|&r| labels[r]).collect(),
            weights,
            n_features: d,
            n_classes,
        }
    }

    fn n_rows(&self) -> usize {
        self.labels.len()
    }
}

/// Rows handled together by the kernels: each weight and gradient row is loaded once
/// per `ROW_BLOCK` data rows (the loads of `w` and `g`, not of the data, bound a
/// one-row kernel).
const ROW_BLOCK: usize = 4;

/// `z_rc = Σ_j x_rj·w_jc` for `ROW_BLOCK` rows (`xs`, each of length `w.len()`).
#[inline(always)]
fn logits_block(xs: [&[f32]; ROW_BLOCK], w: &[[f64; LANES]]) -> [[f64; LANES]; ROW_BLOCK] {
    let mut z = [[0.0f64; LANES]; ROW_BLOCK];
    for (j, wj) in w.iter().enumerate() {
        for (zr, x) in z.iter_mut().zip(&xs) {
            let xv = f64::from(x[j]);
            for c in 0..LANES {
                zr[c] += xv * wj[c];
            }
        }
    }
    z
}

/// `g_jc += Σ_r x_rj·r_rc` for `ROW_BLOCK` rows.
#[inline(always)]
fn accumulate_block(
    xs: [&[f32]; ROW_BLOCK],
    r: &[[f64; LANES]; ROW_BLOCK],
    g: &mut [[f64; LANES]],
) {
    for (j, gj) in g.iter_mut().enumerate() {
        let mut acc = *gj;
        for (rr, x) in r.iter().zip(&xs) {
            let xv = f64::from(x[j]);
            for c in 0..LANES {
                acc[c] += xv * rr[c];
            }
        }
        *gj = acc;
    }
}

/// Rows per parallel task: enough to amortise a task's private gradient.
const ROWS_PER_TASK: usize = 1024;

/// The penalised loss of [`Design`] at penalty `λ`, as an [`Objective`] over
/// `θ = [vec(W) (column-major d × K), b]`.
#[derive(Debug)]
pub(crate) struct Loss<'a> {
    pub(crate) design: &'a Design,
    pub(crate) lambda: f64,
}

/// `log Σ exp(z)` over the first `k` lanes and their softmax into `p`.
fn log_softmax(z: &[f64], p: &mut [f64]) -> f64 {
    let max = z.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v));
    let mut sum = 0.0;
    for (pi, &zi) in p.iter_mut().zip(z) {
        *pi = (zi - max).exp();
        sum += *pi;
    }
    p.iter_mut().for_each(|pi| *pi /= sum);
    max + sum.ln()
}

/// `θ` as `d` rows of four lanes (absent classes zero), and `b`.
fn unpack(theta: &[f64], d: usize, k: usize) -> Vec<[f64; LANES]> {
    let mut w = vec![[0.0; LANES]; d];
    for c in 0..k {
        for (j, wj) in w.iter_mut().enumerate() {
            wj[c] = theta[c * d + j];
        }
    }
    w
}

impl Objective for Loss<'_> {
    fn dim(&self) -> usize {
        (self.design.n_features + 1) * self.design.n_classes
    }

    fn value_grad(&mut self, theta: &[f64], grad: &mut [f64]) -> f64 {
        let design = self.design;
        let (d, k) = (design.n_features, design.n_classes);
        let w = unpack(theta, d, k);
        let b = &theta[d * k..];
        // One pass over the rows per task: logits, loss, residuals and Xᵀ·R together.
        let parts: Vec<(f64, Vec<[f64; LANES]>, [f64; LANES])> = design
            .rows
            .par_chunks(ROWS_PER_TASK * d)
            .enumerate()
            .map(|(t, chunk)| {
                // Compiled for the widest SIMD the CPU has, chosen at run time (pulp).
                pulp::Arch::new().dispatch(|| {
                    let mut g = vec![[0.0; LANES]; d];
                    let mut gb = [0.0; LANES];
                    let mut loss = 0.0;
                    let n_rows = chunk.len() / d;
                    let mut i = 0;
                    while i < n_rows {
                        // A block of ROW_BLOCK rows; the last one repeats its final row
                        // with zero weight.
                        let rows: [usize; ROW_BLOCK] =
                            std::array::from_fn(|u| (i + u).min(n_rows - 1));
                        let xs = rows.map(|r| &chunk[r * d..(r + 1) * d]);
                        let z = logits_block(xs, &w);
                        let mut r = [[0.0; LANES]; ROW_BLOCK];
                        for u in 0..ROW_BLOCK.min(n_rows - i) {
                            let row = t * ROWS_PER_TASK + i + u;
                            let (y, s) = (design.labels[row], design.weights[row]);
                            let mut zu = z[u];
                            for c in 0..k {
                                zu[c] += b[c];
                            }
                            let mut p = [0.0; LANES];
                            let lse = log_softmax(&zu[..k], &mut p[..k]);
                            loss += s * (lse - zu[y]);
                            for c in 0..k {
                                r[u][c] = s * (p[c] - if c == y { 1.0 } else { 0.0 });
                                gb[c] += r[u][c];
                            }
                        }
                        accumulate_block(xs, &r, &mut g);
                        i += ROW_BLOCK;
                    }
                    (loss, g, gb)
                })
            })
            .collect();
        // Summed in task order: the same value on every run.
        let mut value = 0.0;
        grad.fill(0.0);
        for (loss, g, gb) in &parts {
            value += loss;
            for c in 0..k {
                for (j, gj) in g.iter().enumerate() {
                    grad[c * d + j] += gj[c];
                }
                grad[d * k + c] += gb[c];
            }
        }
        let mut penalty = 0.0;
        for (g, &t) in grad[..d * k].iter_mut().zip(&theta[..d * k]) {
            *g += self.lambda * t;
            penalty += t * t;
        }
        value + 0.5 * self.lambda * penalty
    }
}

/// A fitted classifier, the versioned artefact a model row stores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// The patch definition the model reads.
    pub feature: FeatureDef,
    /// The classes the model tells apart, in coefficient order; `none` first.
    pub classes: Vec<Class>,
    /// Standardisation of the features.
    pub standardiser: Standardiser,
    /// `W`, class-major: `coefficients[c·d + j]`.
    pub coefficients: Vec<f32>,
    /// `b`, one per class.
    pub intercepts: Vec<f64>,
    /// The penalty `λ` it was trained with.
    pub lambda: f64,
    /// A patch is a defect when `1 − P(none) > threshold`.
    pub threshold: f64,
}

/// A model's decision on one patch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Decision {
    /// The class called.
    pub class: Class,
    /// `P(class)` of the called class.
    pub probability: f64,
    /// `1 − P(none)`: the score compared with the threshold.
    pub defect_score: f64,
    /// `P(c)` for every class of the model, in its order.
    pub probabilities: Vec<f64>,
}

impl Model {
    /// Whether the model reads the patches this build computes.
    pub fn reads_current_features(&self) -> Result<(), DetectError> {
        if self.feature == FeatureDef::CURRENT {
            Ok(())
        } else {
            Err(DetectError::InvalidParam {
                field: "feature",
                reason: format!(
                    "the model reads feature version {} ({} × {}), this build computes version {}",
                    self.feature.version,
                    self.feature.n_bins,
                    self.feature.n_frames,
                    FeatureDef::CURRENT.version
                ),
            })
        }
    }

    /// Checks that the parts fit together (a model read back from storage).
    pub fn validate(&self) -> Result<(), DetectError> {
        let d = self.feature.len();
        let k = self.classes.len();
        let bad = |field, reason: String| Err(DetectError::InvalidParam { field, reason });
        if k < 2 || self.classes.first() != Some(&Class::None) {
            return bad("classes", "must start with none and hold >= 2".to_owned());
        }
        for (what, got, expected) in [
            ("standardiser.mean", self.standardiser.mean.len(), d),
            ("standardiser.scale", self.standardiser.scale.len(), d),
            ("coefficients", self.coefficients.len(), d * k),
            ("intercepts", self.intercepts.len(), k),
        ] {
            if got != expected {
                return Err(DetectError::Dimension {
                    what,
                    got,
                    expected,
                });
            }
        }
        let finite = self.coefficients.iter().all(|v| v.is_finite())
            && self.standardiser.mean.iter().all(|v| v.is_finite())
            && self
                .standardiser
                .scale
                .iter()
                .all(|v| v.is_finite() && *v > 0.0)
            && self.intercepts.iter().all(|v| v.is_finite());
        if !finite {
            return Err(DetectError::NonFinite {
                what: "a model parameter",
            });
        }
        if !(0.0..=1.0).contains(&self.threshold) {
            return bad(
                "threshold",
                format!("must be in [0, 1], got {}", self.threshold),
            );
        }
        Ok(())
    }

    /// `P(c | patch)` for the model's classes; `work` is scratch of the patch's length.
    pub fn probabilities(&self, patch: &[f32], work: &mut Vec<f32>) -> Vec<f64> {
        let d = self.feature.len();
        work.clear();
        work.extend_from_slice(&patch[..d]);
        self.standardiser.apply(work);
        let z: Vec<f64> = self
            .coefficients
            .chunks_exact(d)
            .zip(&self.intercepts)
            .map(|(wc, bc)| {
                wc.iter()
                    .zip(work.iter())
                    .map(|(a, x)| f64::from(*a) * f64::from(*x))
                    .sum::<f64>()
                    + bc
            })
            .collect();
        let mut p = vec![0.0; z.len()];
        log_softmax(&z, &mut p);
        p
    }

    /// The decision rule: a defect when `1 − P(none) > threshold`, of the most
    /// probable defect class; `none` otherwise.
    pub fn decide(&self, patch: &[f32], work: &mut Vec<f32>) -> Decision {
        let p = self.probabilities(patch, work);
        decide(&self.classes, p, self.threshold)
    }
}

/// [`Model::decide`] on given probabilities (also used on out-of-fold ones).
pub(crate) fn decide(classes: &[Class], p: Vec<f64>, threshold: f64) -> Decision {
    let defect_score = 1.0 - p[0];
    let (best, p_best) =
        p.iter()
            .enumerate()
            .skip(1)
            .fold((1, f64::NEG_INFINITY), |(bi, bp), (i, &pi)| {
                if pi > bp { (i, pi) } else { (bi, bp) }
            });
    if defect_score > threshold {
        Decision {
            class: classes[best],
            probability: p_best,
            defect_score,
            probabilities: p,
        }
    } else {
        Decision {
            class: Class::None,
            probability: p[0],
            defect_score,
            probabilities: p,
        }
    }
}

/// `θ` → class-major coefficients and intercepts, un-transposed for a [`Model`].
pub(crate) fn split_theta(theta: &[f64], d: usize, k: usize) -> (Vec<f32>, Vec<f64>) {
    #[allow(clippy::cast_possible_truncation)]
    let w = theta[..d * k].iter().map(|&v| v as f32).collect();
    (w, theta[d * k..].to_vec())
}

/// Class probabilities of the design's rows for parameters `θ`.
pub(crate) fn predict_design(design: &Design, theta: &[f64]) -> Vec<Vec<f64>> {
    let (d, k) = (design.n_features, design.n_classes);
    let w = unpack(theta, d, k);
    let b = &theta[d * k..];
    let mut out = vec![Vec::new(); design.n_rows()];
    out.par_chunks_mut(ROW_BLOCK)
        .zip(design.rows.par_chunks(ROW_BLOCK * d))
        .for_each(|(o, chunk)| {
            let n_rows = o.len();
            let xs: [&[f32]; ROW_BLOCK] =
                std::array::from_fn(|u| &chunk[u.min(n_rows - 1) * d..(u.min(n_rows - 1) + 1) * d]);
            let z = pulp::Arch::new().dispatch(|| logits_block(xs, &w));
            for (ou, zu) in o.iter_mut().zip(z) {
                let zb: Vec<f64> = (0..k).map(|c| zu[c] + b[c]).collect();
                let mut p = vec![0.0; k];
                log_softmax(&zb, &mut p);
                *ou = p;
            }
        });
    out
}
