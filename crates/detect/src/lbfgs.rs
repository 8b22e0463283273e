//! Limited-memory BFGS with a strong-Wolfe line search (Nocedal & Wright,
//! *Numerical Optimization*, 2nd ed.: Algorithm 7.4 for the two-loop recursion,
//! Algorithms 3.5/3.6 for the line search, eq. (7.20) for the initial Hessian
//! scaling `γ = sᵀy / yᵀy`).
//!
//! Minimises a smooth `f: ℝⁿ → ℝ` given its value and gradient. Stops when
//! `‖∇f‖∞ ≤ grad_tol` (the first-order optimality the caller asks for), when a
//! step no longer lowers `f` by more than `rel_f_tol·max(|f|, 1)`, or after
//! `max_iter` iterations.

use crate::DetectError;

/// A smooth objective: value and gradient at `x`.
pub trait Objective {
    /// Number of variables.
    fn dim(&self) -> usize;
    /// `f(x)`, writing `∇f(x)` into `grad` (`grad.len() == dim()`).
    fn value_grad(&mut self, x: &[f64], grad: &mut [f64]) -> f64;
}

/// Unchecked optimiser settings; [`LbfgsParams::validate`] checks them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LbfgsParams {
    /// Correction pairs kept, `m >= 1` (3–20 is usual).
    pub memory: usize,
    /// Iteration limit, `>= 1`.
    pub max_iter: usize,
    /// Convergence when `‖∇f‖∞ <= grad_tol`, `> 0`.
    pub grad_tol: f64,
    /// Convergence when an iteration lowers `f` by at most `rel_f_tol·max(|f|, 1)`,
    /// `>= 0`; `0` turns the test off.
    pub rel_f_tol: f64,
}

impl Default for LbfgsParams {
    fn default() -> Self {
        Self {
            memory: 10,
            max_iter: 1000,
            grad_tol: 1e-5,
            rel_f_tol: 1e-12,
        }
    }
}

/// Settings checked by [`LbfgsParams::validate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidLbfgsParams(LbfgsParams);

impl ValidLbfgsParams {
    /// The same settings with `grad_tol` at most `tol` (finite, `> 0`; else unchanged).
    pub fn with_grad_tol_at_most(self, tol: f64) -> Self {
        let mut p = self.0;
        if tol.is_finite() && tol > 0.0 {
            p.grad_tol = p.grad_tol.min(tol);
        }
        Self(p)
    }
}

impl LbfgsParams {
    /// Every out-of-range field, or the checked settings.
    pub fn validate(self) -> Result<ValidLbfgsParams, DetectError> {
        let mut bad = Vec::new();
        if self.memory == 0 {
            bad.push(("memory", "must be >= 1".to_owned()));
        }
        if self.max_iter == 0 {
            bad.push(("max_iter", "must be >= 1".to_owned()));
        }
        if !(self.grad_tol.is_finite() && self.grad_tol > 0.0) {
            bad.push((
                "grad_tol",
                format!("must be finite and > 0, got {}", self.grad_tol),
            ));
        }
        if !(self.rel_f_tol.is_finite() && self.rel_f_tol >= 0.0) {
            bad.push((
                "rel_f_tol",
                format!("must be finite and >= 0, got {}", self.rel_f_tol),
            ));
        }
        match bad.into_iter().next() {
            None => Ok(ValidLbfgsParams(self)),
            Some((field, reason)) => Err(DetectError::InvalidParam { field, reason }),
        }
    }
}

/// Why the iteration stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// `‖∇f‖∞ <= grad_tol`.
    Gradient,
    /// The decrease of `f` fell below `rel_f_tol`.
    FunctionChange,
    /// `max_iter` reached first.
    IterationLimit,
    /// No step satisfying the Wolfe conditions was found along a descent direction
    /// (at the limit of floating-point resolution).
    LineSearch,
}

/// Outcome of [`minimise`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LbfgsReport {
    /// Iterations taken.
    pub iterations: usize,
    /// Value/gradient evaluations.
    pub evaluations: usize,
    /// `f` at the returned point.
    pub value: f64,
    /// `‖∇f‖∞` there.
    pub grad_inf_norm: f64,
    /// Why it stopped.
    pub termination: Termination,
}

impl LbfgsReport {
    /// Whether the stop was a convergence test (gradient or function change).
    pub fn converged(&self) -> bool {
        matches!(
            self.termination,
            Termination::Gradient | Termination::FunctionChange
        )
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn inf_norm(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Minimise `obj` from `x` (overwritten with the minimiser). `keep_going(iteration)`
/// is called after every iteration; returning `false` stops with
/// [`DetectError::Cancelled`] (the caller's cancel flag).
pub fn minimise(
    obj: &mut dyn Objective,
    x: &mut [f64],
    params: ValidLbfgsParams,
    keep_going: &dyn Fn(usize) -> bool,
) -> Result<LbfgsReport, DetectError> {
    let p = params.0;
    let n = obj.dim();
    if x.len() != n {
        return Err(DetectError::Dimension {
            what: "x",
            got: x.len(),
            expected: n,
        });
    }
    let mut g = vec![0.0; n];
    let mut f = obj.value_grad(x, &mut g);
    let mut evaluations = 1;
    if !f.is_finite() || g.iter().any(|v| !v.is_finite()) {
        return Err(DetectError::NonFinite {
            what: "objective at the starting point",
        });
    }
    // Correction pairs (s, y, 1/yᵀs), oldest first, in a ring.
    let mut pairs: std::collections::VecDeque<(Vec<f64>, Vec<f64>, f64)> =
        std::collections::VecDeque::with_capacity(p.memory);
    let mut d = vec![0.0; n];
    let mut alpha = vec![0.0; p.memory];
    let mut x_new = vec![0.0; n];
    let mut g_new = vec![0.0; n];
    let report = |iterations, evaluations, value, g: &[f64], termination| LbfgsReport {
        iterations,
        evaluations,
        value,
        grad_inf_norm: inf_norm(g),
        termination,
    };
    for iter in 0..p.max_iter {
        if inf_norm(&g) <= p.grad_tol {
            return Ok(report(iter, evaluations, f, &g, Termination::Gradient));
        }
        // Two-loop recursion: d = −H·g.
        d.iter_mut().zip(&g).for_each(|(di, gi)| *di = -gi);
        for (k, (s, y, rho)) in pairs.iter().enumerate().rev() {
            alpha[k] = rho * dot(s, &d);
            d.iter_mut()
                .zip(y)
                .for_each(|(di, yi)| *di -= alpha[k] * yi);
        }
        let gamma = pairs
            .back()
            .map_or(1.0 / inf_norm(&g).max(1.0), |(s, y, _)| {
                dot(s, y) / dot(y, y)
            });
        d.iter_mut().for_each(|di| *di *= gamma);
        for (k, (s, y, rho)) in pairs.iter().enumerate() {
            let beta = rho * dot(y, &d);
            d.iter_mut()
                .zip(s)
                .for_each(|(di, si)| *di += (alpha[k] - beta) * si);
        }
        let mut slope = dot(&g, &d);
        if slope >= 0.0 {
            // Not a descent direction (rounding in the recursion): restart from −g.
            pairs.clear();
            d.iter_mut()
                .zip(&g)
                .for_each(|(di, gi)| *di = -gi / inf_norm(&g).max(1.0));
            slope = dot(&g, &d);
        }
        let mut line = Line {
            obj,
            x,
            d: &d,
            x_new: &mut x_new,
            g_new: &mut g_new,
            f0: f,
            slope0: slope,
            evaluations: 0,
        };
        let found = line.search();
        evaluations += line.evaluations;
        let Some(f_new) = found else {
            return Ok(report(iter, evaluations, f, &g, Termination::LineSearch));
        };
        let s: Vec<f64> = x_new.iter().zip(x.iter()).map(|(a, b)| a - b).collect();
        let y: Vec<f64> = g_new.iter().zip(&g).map(|(a, b)| a - b).collect();
        let ys = dot(&y, &s);
        let decrease = f - f_new;
        x.copy_from_slice(&x_new);
        g.copy_from_slice(&g_new);
        f = f_new;
        // Curvature condition; the strong Wolfe step guarantees it up to rounding.
        if ys > f64::EPSILON * dot(&y, &y) {
            if pairs.len() == p.memory {
                pairs.pop_front();
            }
            pairs.push_back((s, y, 1.0 / ys));
        }
        if !keep_going(iter + 1) {
            return Err(DetectError::Cancelled);
        }
        if p.rel_f_tol > 0.0 && decrease <= p.rel_f_tol * f.abs().max(1.0) {
            let t = if inf_norm(&g) <= p.grad_tol {
                Termination::Gradient
            } else {
                Termination::FunctionChange
            };
            return Ok(report(iter + 1, evaluations, f, &g, t));
        }
    }
    let t = if inf_norm(&g) <= p.grad_tol {
        Termination::Gradient
    } else {
        Termination::IterationLimit
    };
    Ok(report(p.max_iter, evaluations, f, &g, t))
}

/// Sufficient decrease (Armijo) and curvature constants of the strong Wolfe
/// conditions: `f(x+αd) ≤ f + c₁α∇fᵀd` and `|∇f(x+αd)ᵀd| ≤ c₂|∇fᵀd|`.
const C1: f64 = 1e-4;
const C2: f64 = 0.9;
/// Trial steps per line search before giving up.
const MAX_TRIALS: usize = 40;

/// One trial of the line search: `φ(α) = f(x + α·d)` and `φ'(α) = ∇f(x + α·d)ᵀd`.
#[derive(Clone, Copy)]
struct Trial {
    step: f64,
    value: f64,
    slope: f64,
}

/// The line `x + α·d` searched from `(φ(0), φ'(0)) = (f0, slope0)`; the last trial's
/// point and gradient are left in `x_new`, `g_new`.
struct Line<'a> {
    obj: &'a mut dyn Objective,
    x: &'a [f64],
    d: &'a [f64],
    x_new: &'a mut [f64],
    g_new: &'a mut [f64],
    f0: f64,
    slope0: f64,
    evaluations: usize,
}

impl Line<'_> {
    fn eval(&mut self, step: f64) -> Trial {
        for ((xn, xi), di) in self.x_new.iter_mut().zip(self.x).zip(self.d) {
            *xn = xi + step * di;
        }
        self.evaluations += 1;
        let value = self.obj.value_grad(self.x_new, self.g_new);
        let slope = dot(self.g_new, self.d);
        if value.is_finite() && slope.is_finite() {
            Trial { step, value, slope }
        } else {
            // Outside the objective's domain: a very high value, so the search backs off.
            Trial {
                step,
                value: f64::INFINITY,
                slope: f64::NAN,
            }
        }
    }

    fn armijo_fails(&self, t: Trial) -> bool {
        t.value > self.f0 + C1 * t.step * self.slope0
    }

    /// Hager & Zhang's approximate Wolfe conditions (SIAM J. Optim. 16, 2005):
    /// `(2c₁ − 1)φ'(0) ≥ φ'(α) ≥ c₂φ'(0)` while `φ(α)` is within rounding of `φ(0)`.
    /// Near the minimum the decrease `~‖∇f‖²/curvature` falls below what f64
    /// resolves in `f`, and the slopes, still accurate, decide.
    fn approximately_wolfe(&self, t: Trial) -> bool {
        // Hager & Zhang take 1e-6·|f|; a sum of many terms rounds to ~1e-13·|f|.
        let rounding = 1e-10 * self.f0.abs().max(f64::MIN_POSITIVE);
        (t.value - self.f0).abs() <= rounding
            && t.slope <= (2.0 * C1 - 1.0) * self.slope0
            && t.slope >= C2 * self.slope0
    }

    fn curvature_holds(&self, t: Trial) -> bool {
        t.slope.abs() <= -C2 * self.slope0
    }

    /// Strong-Wolfe search from `α = 1` (N&W Algorithm 3.5): `f` at the accepted
    /// point (left in `x_new`, `g_new`), if one was found.
    fn search(&mut self) -> Option<f64> {
        let mut prev = Trial {
            step: 0.0,
            value: self.f0,
            slope: self.slope0,
        };
        let mut step = 1.0;
        for trial in 0..MAX_TRIALS {
            let cur = self.eval(step);
            if self.approximately_wolfe(cur) {
                return Some(cur.value);
            }
            if self.armijo_fails(cur) || (trial > 0 && cur.value >= prev.value) {
                return self.zoom(prev, cur);
            }
            if self.curvature_holds(cur) {
                return Some(cur.value);
            }
            if cur.slope >= 0.0 {
                return self.zoom(cur, prev);
            }
            prev = cur;
            step *= 2.0;
        }
        None
    }

    /// Zoom between `lo` (lower value, sufficient decrease) and `hi` (N&W Algorithm
    /// 3.6) with a safeguarded cubic step.
    fn zoom(&mut self, mut lo: Trial, mut hi: Trial) -> Option<f64> {
        for _ in 0..MAX_TRIALS {
            let (a, b) = (lo.step.min(hi.step), lo.step.max(hi.step));
            let width = b - a;
            if width <= f64::EPSILON * b.max(1e-300) {
                break;
            }
            // The cubic's minimiser, kept 10 % of the bracket away from its ends.
            let mut step = if hi.value.is_finite() && hi.slope.is_finite() {
                cubic_min(lo, hi).unwrap_or(0.5 * (a + b))
            } else {
                0.5 * (a + b)
            };
            if !(step > a + 0.1 * width && step < b - 0.1 * width) {
                step = 0.5 * (a + b);
            }
            let cur = self.eval(step);
            if self.approximately_wolfe(cur) {
                return Some(cur.value);
            }
            if self.armijo_fails(cur) || cur.value >= lo.value {
                hi = cur;
            } else {
                if self.curvature_holds(cur) {
                    return Some(cur.value);
                }
                if cur.slope * (hi.step - lo.step) >= 0.0 {
                    hi = lo;
                }
                lo = cur;
            }
        }
        // The bracket collapsed: accept `lo` if it lowered f at all (evaluated again,
        // since `x_new` holds the last trial).
        (lo.step > 0.0 && lo.value < self.f0).then(|| self.eval(lo.step).value)
    }
}

/// Minimiser of the cubic through `(a, φa, φ'a)` and `(b, φb, φ'b)` (N&W eq. 3.59),
/// `None` when it does not exist.
fn cubic_min(a: Trial, b: Trial) -> Option<f64> {
    let d1 = a.slope + b.slope - 3.0 * (a.value - b.value) / (a.step - b.step);
    let disc = d1 * d1 - a.slope * b.slope;
    if disc.is_nan() || disc < 0.0 {
        return None;
    }
    let d2 = (b.step - a.step).signum() * disc.sqrt();
    let t = b.step - (b.step - a.step) * (b.slope + d2 - d1) / (b.slope - a.slope + 2.0 * d2);
    t.is_finite().then_some(t)
}
