//! A squat's size from its signature, beyond the seed: ridge regression of `ln depth`
//! and `ln length` on the standardised patch, `ln v` and `ln peak`.
//!
//! **Fit.** In the dual: with `X` the standardised rows (zero column means over the
//! training rows) and `y` a centred target, `α = (X Xᵀ + λI)⁻¹ y` and `w = Xᵀ α`
//! minimise `‖y − Xw‖² + λ‖w‖²`; the intercept is `ȳ`. The Gram matrix is `n × n`
//! (squat rows), cheap beside the `n × p` design. λ is chosen among multiples of the
//! mean diagonal of the Gram matrix by grouped K-fold cross-validation (a defect's
//! passages in one fold), each fold standardised on its own training rows.
//!
//! **Uncertainty.** The out-of-fold residual standard deviation at the chosen λ, per
//! target, in `ln` units: an estimate `d` stands for `d · e^{±σ}` (one σ).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::DetectError;
use crate::logistic::Standardiser;
use crate::train::folds_of;

/// Penalties tried, as multiples of the mean diagonal of the Gram matrix.
const LAMBDA_FACTORS: [f64; 6] = [1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0];
/// Fewest rows (and groups) a size model is fitted from.
pub const MIN_SIZE_ROWS: usize = 20;
/// Most rows used (a reproducible choice): the Cholesky factorisation is `n³/3`.
const MAX_SIZE_ROWS: usize = 3000;
/// Folds of the penalty search.
const FOLDS: usize = 3;

/// A fitted linear predictor on standardised inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ridge {
    /// One weight per standardised input.
    pub weights: Vec<f32>,
    /// The target's mean over the training rows.
    pub intercept: f64,
}

/// The size model a detector carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SizeModel {
    /// Standardisation of the inputs: the patch, then `ln v` (m/s), then `ln peak`
    /// (m/s²).
    pub standardiser: Standardiser,
    /// `ln depth` (m).
    pub depth: Ridge,
    /// `ln length` (m).
    pub length: Ridge,
    /// The penalty chosen.
    pub lambda: f64,
    /// Out-of-fold residual standard deviation of `ln depth`.
    pub depth_ln_sd: f64,
    /// Out-of-fold residual standard deviation of `ln length`.
    pub length_ln_sd: f64,
    /// Rows it was fitted on.
    pub rows: usize,
}

/// A size estimate with its one-σ factor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SizeEstimate {
    /// Depth, m.
    pub depth_m: f64,
    /// Length along the rail, m.
    pub length_m: f64,
    /// σ of `ln depth`.
    pub depth_ln_sd: f64,
    /// σ of `ln length`.
    pub length_ln_sd: f64,
}

/// One training row: a squat passage of known size.
#[derive(Debug, Clone, Copy)]
pub struct SizeRow<'a> {
    /// Its patch.
    pub patch: &'a [f32],
    /// Vehicle speed, m/s.
    pub speed_m_per_s: f64,
    /// High-passed peak, m/s².
    pub peak_m_per_s2: f64,
    /// True depth, m.
    pub depth_m: f64,
    /// True length, m.
    pub length_m: f64,
    /// Its cross-validation group (the defect).
    pub group: u64,
}

#[allow(clippy::cast_possible_truncation)]
fn inputs(patch: &[f32], speed_m_per_s: f64, peak_m_per_s2: f64, out: &mut Vec<f32>) {
    out.clear();
    out.extend_from_slice(patch);
    out.push(speed_m_per_s.max(0.1).ln() as f32);
    out.push(peak_m_per_s2.max(1e-3).ln() as f32);
}

/// Standardised, row-major inputs of `rows` under `s`.
fn design(rows: &[SizeRow<'_>], s: &Standardiser) -> Vec<f32> {
    let mut x = Vec::new();
    let mut buf = Vec::new();
    for r in rows {
        inputs(r.patch, r.speed_m_per_s, r.peak_m_per_s2, &mut buf);
        s.apply(&mut buf);
        x.extend_from_slice(&buf);
    }
    x
}

/// `X Xᵀ` of `n` rows of `p` columns, f64.
fn gram(x: &[f32], n: usize, p: usize) -> DMatrix<f64> {
    let mut k = DMatrix::zeros(n, n);
    for i in 0..n {
        let a = &x[i * p..(i + 1) * p];
        for j in 0..=i {
            let b = &x[j * p..(j + 1) * p];
            let dot: f64 = a
                .iter()
                .zip(b)
                .map(|(u, v)| f64::from(*u) * f64::from(*v))
                .sum();
            k[(i, j)] = dot;
            k[(j, i)] = dot;
        }
    }
    k
}

/// The ridge fits of every target at penalty `lambda`, from the standardised rows `x`.
fn solve(
    x: &[f32],
    k: &DMatrix<f64>,
    p: usize,
    targets: &[Vec<f64>],
    lambda: f64,
) -> Result<Vec<Ridge>, DetectError> {
    let n = k.nrows();
    let mut a = k.clone();
    for i in 0..n {
        a[(i, i)] += lambda;
    }
    let chol = a.cholesky().ok_or(DetectError::NonFinite {
        what: "the size model's regularised Gram matrix (not positive definite)",
    })?;
    targets
        .iter()
        .map(|y| {
            #[allow(clippy::cast_precision_loss)]
            let mean = y.iter().sum::<f64>() / n as f64;
            let alpha = chol.solve(&DVector::from_iterator(n, y.iter().map(|v| v - mean)));
            let mut w = vec![0.0f64; p];
            for (i, ai) in alpha.iter().enumerate() {
                for (wj, xj) in w.iter_mut().zip(&x[i * p..(i + 1) * p]) {
                    *wj += ai * f64::from(*xj);
                }
            }
            if !w.iter().all(|v| v.is_finite()) {
                return Err(DetectError::NonFinite {
                    what: "size model weights",
                });
            }
            #[allow(clippy::cast_possible_truncation)]
            Ok(Ridge {
                weights: w.iter().map(|&v| v as f32).collect(),
                intercept: mean,
            })
        })
        .collect()
}

impl Ridge {
    fn predict(&self, x: &[f32]) -> f64 {
        self.intercept
            + self
                .weights
                .iter()
                .zip(x)
                .map(|(w, v)| f64::from(*w) * f64::from(*v))
                .sum::<f64>()
    }
}

/// Fits a size model on `rows` (module docs); `keep_going` is asked between fits.
pub fn fit_size(
    rows: &[SizeRow<'_>],
    keep_going: &dyn Fn() -> bool,
) -> Result<SizeModel, DetectError> {
    let mut groups: Vec<u64> = rows.iter().map(|r| r.group).collect();
    groups.sort_unstable();
    groups.dedup();
    if rows.len() < MIN_SIZE_ROWS || groups.len() < FOLDS {
        return Err(DetectError::Dataset(format!(
            "a size model needs at least {MIN_SIZE_ROWS} squat passages of known size from \
             {FOLDS} squats, got {} from {}",
            rows.len(),
            groups.len()
        )));
    }
    for (i, r) in rows.iter().enumerate() {
        let ok = [r.speed_m_per_s, r.peak_m_per_s2, r.depth_m, r.length_m]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0);
        if !ok {
            return Err(DetectError::Dataset(format!(
                "size row {i}: speed, peak, depth and length must be finite and > 0"
            )));
        }
    }
    // A reproducible subset when there are too many rows: every k-th.
    let step = rows.len().div_ceil(MAX_SIZE_ROWS);
    let rows: Vec<SizeRow<'_>> = rows.iter().step_by(step).copied().collect();
    let n = rows.len();
    let p = rows[0].patch.len() + 2;
    let ln_depth: Vec<f64> = rows.iter().map(|r| r.depth_m.ln()).collect();
    let ln_length: Vec<f64> = rows.iter().map(|r| r.length_m.ln()).collect();
    let labels = vec![crate::Class::Squat; n];
    let row_groups: Vec<u64> = rows.iter().map(|r| r.group).collect();
    let fold_of = folds_of(&labels, &row_groups, FOLDS);
    // Out-of-fold squared errors per penalty factor and target.
    let mut sse = vec![[0.0f64; 2]; LAMBDA_FACTORS.len()];
    for f in 0..FOLDS {
        let train: Vec<SizeRow<'_>> = (0..n)
            .filter(|&i| fold_of[i] != f)
            .map(|i| rows[i])
            .collect();
        let test: Vec<usize> = (0..n).filter(|&i| fold_of[i] == f).collect();
        if train.is_empty() || test.is_empty() {
            continue;
        }
        let s = standardiser_of(&train, p);
        let x = design(&train, &s);
        let k = gram(&x, train.len(), p);
        let scale = mean_diagonal(&k);
        let targets: Vec<Vec<f64>> = [&ln_depth, &ln_length]
            .iter()
            .map(|t| (0..n).filter(|&i| fold_of[i] != f).map(|i| t[i]).collect())
            .collect();
        let test_rows: Vec<SizeRow<'_>> = test.iter().map(|&i| rows[i]).collect();
        let xt = design(&test_rows, &s);
        for (li, factor) in LAMBDA_FACTORS.iter().enumerate() {
            if !keep_going() {
                return Err(DetectError::Cancelled);
            }
            let fits = solve(&x, &k, p, &targets, factor * scale)?;
            for (ti, &i) in test.iter().enumerate() {
                let xi = &xt[ti * p..(ti + 1) * p];
                sse[li][0] += (fits[0].predict(xi) - ln_depth[i]).powi(2);
                sse[li][1] += (fits[1].predict(xi) - ln_length[i]).powi(2);
            }
        }
    }
    let best = (0..LAMBDA_FACTORS.len())
        .min_by(|&a, &b| (sse[a][0] + sse[a][1]).total_cmp(&(sse[b][0] + sse[b][1])))
        .unwrap_or(0);
    let s = standardiser_of(&rows, p);
    let x = design(&rows, &s);
    let k = gram(&x, n, p);
    let lambda = LAMBDA_FACTORS[best] * mean_diagonal(&k);
    let fits = solve(&x, &k, p, &[ln_depth, ln_length], lambda)?;
    #[allow(clippy::cast_precision_loss)]
    let sd = |t: usize| (sse[best][t] / n as f64).sqrt();
    let mut fits = fits.into_iter();
    Ok(SizeModel {
        standardiser: s,
        depth: fits.next().expect("two targets"),
        length: fits.next().expect("two targets"),
        lambda,
        depth_ln_sd: sd(0),
        length_ln_sd: sd(1),
        rows: n,
    })
}

fn standardiser_of(rows: &[SizeRow<'_>], p: usize) -> Standardiser {
    let mut raw = Vec::with_capacity(rows.len() * p);
    let mut buf = Vec::new();
    for r in rows {
        inputs(r.patch, r.speed_m_per_s, r.peak_m_per_s2, &mut buf);
        raw.extend_from_slice(&buf);
    }
    let all: Vec<usize> = (0..rows.len()).collect();
    Standardiser::fit(&raw, p, &all)
}

fn mean_diagonal(k: &DMatrix<f64>) -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let m = k.diagonal().sum() / k.nrows().max(1) as f64;
    m.max(1e-12)
}

impl SizeModel {
    /// Every part finite and of matching length.
    pub fn validate(&self, patch_len: usize) -> Result<(), DetectError> {
        let p = patch_len + 2;
        for (what, got) in [
            ("size standardiser mean", self.standardiser.mean.len()),
            ("size standardiser scale", self.standardiser.scale.len()),
            ("size depth weights", self.depth.weights.len()),
            ("size length weights", self.length.weights.len()),
        ] {
            if got != p {
                return Err(DetectError::Dimension {
                    what,
                    got,
                    expected: p,
                });
            }
        }
        let finite = self
            .depth
            .weights
            .iter()
            .chain(&self.length.weights)
            .chain(&self.standardiser.mean)
            .chain(&self.standardiser.scale)
            .all(|v| v.is_finite())
            && [
                self.depth.intercept,
                self.length.intercept,
                self.depth_ln_sd,
                self.length_ln_sd,
            ]
            .iter()
            .all(|v| v.is_finite());
        if finite {
            Ok(())
        } else {
            Err(DetectError::NonFinite { what: "size model" })
        }
    }

    /// The size of the squat whose patch, speed and peak these are.
    pub fn estimate(
        &self,
        patch: &[f32],
        speed_m_per_s: f64,
        peak_m_per_s2: f64,
        work: &mut Vec<f32>,
    ) -> SizeEstimate {
        inputs(patch, speed_m_per_s, peak_m_per_s2, work);
        self.standardiser.apply(work);
        SizeEstimate {
            depth_m: self.depth.predict(work).exp(),
            length_m: self.length.predict(work).exp(),
            depth_ln_sd: self.depth_ln_sd,
            length_ln_sd: self.length_ln_sd,
        }
    }
}
